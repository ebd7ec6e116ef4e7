"""Tetrahedralization of a closed surface with fTetWild (the optional ``pytetwild`` wheel).

:func:`tetrahedralize` fills a closed genus-0 triangle surface with tetrahedra, ready for
:func:`meshparam.maps.ball.ball_volume_preserving_map`. fTetWild remeshes inside an envelope
(DESIGN.md section 6): the boundary of the solid is *not* the input surface (its vertices are new, it
lies within ``epsilon`` of the input), and it differs from run to run. Surfaces of more than
:data:`DEFAULT_MAX_FACES` faces are decimated first (libigl), which keeps the time near a minute on
2 cores where fTetWild alone takes several.

``pytetwild`` is imported on first use only. Its versions 0.3.0 to 0.4.2 import PyVista (and VTK)
when the package is imported, for an accessor this module does not use; when PyVista is missing the
package is imported with a placeholder for it (see :func:`import_pytetwild`), so only the compiled
fTetWild wrapper and NumPy are needed.
"""
from __future__ import annotations

import importlib
import importlib.util
import logging
import os
import sys
import tempfile
import threading
import time
import types

import numpy as np

from ..errors import BackendUnavailableError, MeshParamError, MeshValidationError, ParameterError
from ..params import MIN_EDGE_LENGTH_FRACTION, check_options

__all__ = ["DEFAULT_EDGE_LENGTH_FRACTION", "DEFAULT_EPSILON", "DEFAULT_MAX_FACES", "import_pytetwild",
           "tetrahedralize"]

log = logging.getLogger(__name__)

#: Default target edge length as a fraction of the bounding-box diagonal (PyMeshLab's convention; fTetWild's own
#: default, bb/20); near the surface the envelope sets the size (docs/decisions.md D14).
DEFAULT_EDGE_LENGTH_FRACTION = 0.05

#: Default envelope size, relative to the bounding-box diagonal (fTetWild's default).
DEFAULT_EPSILON = 1e-3

#: Surfaces with more faces are decimated to this many first (libigl's shortest-edge collapse): fTetWild's own
#: simplification takes minutes on some models, and its solid has fewer boundary faces than that anyway
#: (docs/decisions.md D14).
DEFAULT_MAX_FACES = 10_000

#: Pieces of fTetWild's output that are not face-connected to the largest one are dropped when they
#: hold together at most this fraction of the volume (fTetWild can leave tiny islands near thin parts);
#: larger ones make the result invalid (``components``).
MAX_DROPPED_VOLUME_FRACTION = 0.01

INSTALL_HINT = "pip install pytetwild"

_import_lock = threading.Lock()

#: The module that runs fTetWild in its own process.
_CHILD_MODULE = "meshparam.solid._ftetwild_child"

#: Seconds fTetWild may run before the tetrahedralization is given up (``tetrahedralization_failed``;
#: docs/decisions.md D14). ``MESHPARAM_FTETWILD_TIMEOUT`` (seconds) overrides it.
FTETWILD_TIMEOUT = 600.0


def import_pytetwild():
    """The ``pytetwild`` module, imported now; raises :class:`BackendUnavailableError` if unusable.

    Returns
    -------
    module

    Raises
    ------
    BackendUnavailableError
        ``pytetwild`` is not installed or does not import (exit code 4 on the command line); the
        message says what to install.

    Notes
    -----
    pytetwild 0.3.0-0.4.2 run ``import pyvista`` in ``pytetwild/__init__.py`` only to register a
    ``.tetwild`` accessor on ``pyvista.PolyData`` (a no-op when PyVista lacks the accessor registry).
    When PyVista is not installed, an empty placeholder module stands in for it during that one import
    and is removed right after, so a later ``import pyvista`` is unaffected.
    """
    module = sys.modules.get("pytetwild")
    if module is not None:
        return module
    if importlib.util.find_spec("pytetwild") is None:  # also when sys.modules blocks it with None
        raise BackendUnavailableError(f"tetrahedralization needs pytetwild (fTetWild): {INSTALL_HINT}")
    with _import_lock:
        placeholder = None
        if "pyvista" not in sys.modules and importlib.util.find_spec("pyvista") is None:
            placeholder = types.ModuleType("pyvista")
            placeholder.__doc__ = "meshparam placeholder: PyVista is not installed"
            sys.modules["pyvista"] = placeholder
        try:
            return importlib.import_module("pytetwild")
        except Exception as exc:  # ImportError, or an AttributeError on the placeholder in other versions
            raise BackendUnavailableError(
                f"tetrahedralization needs pytetwild (fTetWild), which did not import "
                f"({type(exc).__name__}: {exc}): {INSTALL_HINT} (versions that need PyVista at import: "
                f"pip install pyvista)") from exc
        finally:
            if placeholder is not None and sys.modules.get("pyvista") is placeholder:
                del sys.modules["pyvista"]


def tetrahedralize(V, F, *, edge_length: float | None = None,
                   edge_length_fraction: float = DEFAULT_EDGE_LENGTH_FRACTION,
                   epsilon: float = DEFAULT_EPSILON, max_faces: int | None = DEFAULT_MAX_FACES,
                   name: str = "mesh"):
    """Fill a closed genus-0 triangle surface with positively oriented tetrahedra (fTetWild).

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
        A closed, genus-0, manifold surface (validate it first, e.g. with
        :func:`meshparam.surface.validation.validate_surface`); inward-facing faces are fine.
    edge_length : float, optional
        Target edge length of the tets, in the units of ``V``. Overrides ``edge_length_fraction``.
    edge_length_fraction : float
        Target edge length as a fraction of the bounding-box diagonal, in ``(0, 1]`` (default
        :data:`DEFAULT_EDGE_LENGTH_FRACTION`). Smaller is finer and slower.
    epsilon : float
        Envelope size: how far the solid's boundary may lie from the surface, as a fraction of the
        bounding-box diagonal, in ``(0, 1)`` (default 1e-3). Smaller is closer and slower.
    max_faces : int or None
        A surface with more faces is first decimated to this many (libigl's shortest-edge collapse,
        :func:`igl.decimate`); ``None`` hands every face to fTetWild (slow on large inputs: minutes).
        The envelope then surrounds the decimated surface (the solid's volume stays within about 1 %
        of the input's on the test models).
    name : str
        Name of the mesh in messages.

    Returns
    -------
    Vt : (nt, 3) float64 array
        Vertices of the solid, every one used by a tet (fTetWild's unreferenced ones are dropped).
    Tt : (kt, 4) int64 array
        Tetrahedra, positively oriented (``det[p1 - p0, p2 - p0, p3 - p0] > 0``).

    Raises
    ------
    BackendUnavailableError
        pytetwild is not installed (``pip install pytetwild``).
    MeshParamError
        Arrays of the wrong shape, or an option out of range (the message names it and its value).
    MeshValidationError
        The solid fTetWild returned is not one solid with one closed genus-0 boundary (e.g. a part
        thinner than the edge length vanished or split off); the message names the defect and
        suggests a smaller edge length. ``tetrahedralization_failed``: fTetWild crashed or failed
        (its child process ended by a signal or with an error; named in the message).

    Notes
    -----
    The solid's boundary is fTetWild's remeshed envelope surface, not the input: its vertices do not
    correspond to the input's, and the result differs from run to run (fTetWild is multi-threaded).
    fTetWild's tets come out negatively oriented unless ``vtk_ordering=True``; this function asks
    for VTK ordering and also orients every tet by its signed volume, whatever the version does.
    fTetWild runs in a child process with a temporary working directory (it writes
    ``__tracked_surface.stl`` into the current one, and it can crash on spiked or self-intersecting
    surfaces: ``tetrahedralization_failed`` then). Unreferenced vertices are dropped, and so are detached pieces holding at most
    :data:`MAX_DROPPED_VOLUME_FRACTION` of the volume (with a logged warning); the result is then
    checked by :func:`meshparam.solid.validation.validate_tet_mesh`. Progress: one INFO log record at
    the start and one at the end (the command line prints them).

    Examples
    --------
    >>> Vt, Tt = tetrahedralize(V, F, edge_length_fraction=0.05)  # doctest: +SKIP
    """
    check_options("tetrahedralize", locals())
    from .laplacian import tet_volumes
    from .validation import validate_tet_mesh

    V, F = _coerce_surface(V, F)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if edge_length is not None:
        edge_length = float(edge_length)
        if not (np.isfinite(edge_length) and 0.0 < edge_length):
            raise MeshParamError(f"tetrahedralize: edge_length must be a positive length, got {edge_length!r}")
        if diag > 0 and edge_length / diag > 1.0:
            raise MeshParamError(f"tetrahedralize: edge_length {edge_length:g} exceeds the bounding-box diagonal "
                                 f"{diag:g}")
        if diag > 0 and edge_length / diag < MIN_EDGE_LENGTH_FRACTION:
            raise ParameterError("edge_length", edge_length,
                                 f"at least {MIN_EDGE_LENGTH_FRACTION:g} of the bounding-box diagonal {diag:g} "
                                 f"(fTetWild's work grows with the cube of diagonal / edge length)")
    fraction = float(edge_length_fraction)
    if not (np.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise MeshParamError(f"tetrahedralize: edge_length_fraction must lie in (0, 1], got {edge_length_fraction!r}")
    epsilon = float(epsilon)
    if not (np.isfinite(epsilon) and 0.0 < epsilon < 1.0):
        raise MeshParamError(f"tetrahedralize: epsilon must lie in (0, 1), got {epsilon!r}")
    if not diag > 0:
        raise MeshParamError(f"{name}: the surface has an empty bounding box (diagonal {diag!r})")
    if max_faces is not None and (isinstance(max_faces, bool) or int(max_faces) != max_faces or max_faces < 4):
        raise MeshParamError(f"tetrahedralize: max_faces must be None or an integer of at least 4, got {max_faces!r}")

    import_pytetwild()  # BackendUnavailableError before any work; fTetWild itself runs in a child process
    if max_faces is not None and len(F) > max_faces:
        V, F = _decimate(V, F, int(max_faces), name)
    target = edge_length if edge_length is not None else fraction * diag
    log.info("tetrahedralizing %s (%d vertices, %d faces) with fTetWild: edge length %.4g (%.3g of the "
             "bounding-box diagonal), envelope %.3g ...", name, len(V), len(F), target, target / diag, epsilon)
    t = time.perf_counter()
    Vt, Tt = _run_ftetwild(V, F, min(fraction, 1.0), edge_length, epsilon, name, target)
    seconds = time.perf_counter() - t
    Vt = np.ascontiguousarray(Vt, dtype=np.float64).reshape(-1, 3)
    Tt = np.ascontiguousarray(Tt, dtype=np.int64).reshape(-1, 4)
    if len(Tt) == 0:
        raise MeshValidationError(f"{name} (tetrahedralized)", "empty",
                                  "fTetWild returned no tetrahedra; is the surface closed and of non-zero "
                                  "volume?")

    volumes = tet_volumes(Vt, Tt)
    negative = volumes < 0
    if negative.any():
        Tt[negative] = Tt[negative][:, [0, 1, 3, 2]]
    Tt = _drop_small_pieces(Tt, np.abs(volumes), name)
    used = np.unique(Tt)
    if used.size < len(Vt):
        remap = np.full(len(Vt), -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        Vt, Tt = Vt[used], remap[Tt]

    try:
        info = validate_tet_mesh(Vt, Tt, name=f"{name} (tetrahedralized)")
    except MeshValidationError as err:
        hint = (f" (fTetWild's solid at edge length {target:.4g}, envelope {epsilon:g}; a smaller edge length "
                "or envelope may keep thin parts)")
        defects = [(d, t + hint if i == 0 else t) for i, (d, t) in enumerate(err.defects)]
        raise MeshValidationError(err.mesh, err.defect, err.detail + hint, defects=defects) from None
    log.info("tetrahedralized %s: %d vertices (%d on the boundary), %d tets in %.2f s", name, len(Vt),
             info.n_boundary_vertices, len(Tt), seconds)
    return Vt, np.ascontiguousarray(info.T, dtype=np.int64)


def _run_ftetwild(V, F, fraction, edge_length, epsilon, name, target):
    """fTetWild's ``(V, T)`` for the surface, computed in a child process (see :mod:`._ftetwild_child`).

    A crash of fTetWild (a signal, an abort) or any failure in the child is a
    :class:`MeshValidationError` (``tetrahedralization_failed``) naming the surface, the options and how
    the child ended, never the end of the caller's process.
    """
    import signal
    import subprocess

    package_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryDirectory(prefix="meshparam-ftetwild-") as folder:
        np.savez(os.path.join(folder, "input.npz"), V=V, F=F, fraction=fraction, epsilon=epsilon,
                 edge_length=np.array([] if edge_length is None else [edge_length], dtype=np.float64))
        limit = _timeout()
        try:
            proc = _run_child([sys.executable, "-m", _CHILD_MODULE, folder], folder, env, limit)
        except subprocess.TimeoutExpired:  # the child has been killed
            raise MeshValidationError(
                f"{name} (tetrahedralizing)", "tetrahedralization_failed",
                f"fTetWild did not finish within {limit:g} s at edge length {target:.4g}, envelope {epsilon:g} "
                "(self-intersections can make it grind; MESHPARAM_FTETWILD_TIMEOUT sets the limit): repair the "
                "surface or try another edge length or envelope") from None
        result = os.path.join(folder, "output.npz")
        if proc.returncode == 0 and os.path.exists(result):
            with np.load(result) as data:
                return data["V"], data["T"]
    if proc.returncode < 0:
        try:
            how = f"crashed ({signal.Signals(-proc.returncode).name})"
        except ValueError:
            how = f"crashed (signal {-proc.returncode})"
    else:
        said = " ".join(proc.stderr.decode("utf-8", "replace").split()[-40:])
        how = f"failed (exit {proc.returncode}{': ' + said if said else ''})"
    raise MeshValidationError(
        f"{name} (tetrahedralizing)", "tetrahedralization_failed",
        f"fTetWild {how} at edge length {target:.4g}, envelope {epsilon:g}; spikes or self-intersections can do "
        "this: repair the surface or try another edge length or envelope")


#: fTetWild's most optimisation passes (its ``max_its``): the progress bar's total; it stops sooner once
#: its energy is low enough.
FTETWILD_MAX_PASSES = 80


def _run_child(command, folder, env, limit):
    """Run the fTetWild child, its stdout read as it comes: one tick of the progress stage for each of
    fTetWild's optimisation passes (its ``pass k`` lines). Returns a ``CompletedProcess`` whose ``stderr``
    holds the child's; raises ``subprocess.TimeoutExpired`` (the child killed) after ``limit`` seconds."""
    import selectors
    import subprocess

    from ..progress import advance, stage

    with open(os.path.join(folder, "stderr.txt"), "w+b") as err, \
            stage("fTetWild (a child process)", total=FTETWILD_MAX_PASSES, unit="pass"):
        proc = subprocess.Popen(command, cwd=folder, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=err)
        deadline = time.monotonic() + limit
        pending = b""
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    proc.kill()
                    proc.wait()
                    raise subprocess.TimeoutExpired(command, limit)
                if not sel.select(timeout=min(left, 1.0)):
                    continue
                chunk = os.read(proc.stdout.fileno(), 65536)
                if not chunk:  # the child closed its stdout: it has ended (or is ending)
                    break
                *lines, pending = (pending + chunk).split(b"\n")
                for line in lines:
                    if b"/ pass " in line:
                        advance()
        proc.stdout.close()
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
        err.seek(0)
        return subprocess.CompletedProcess(command, proc.returncode, b"", err.read())


def _timeout() -> float:
    value = os.environ.get("MESHPARAM_FTETWILD_TIMEOUT")
    if value is None:
        return FTETWILD_TIMEOUT
    try:
        limit = float(value)
    except ValueError:
        limit = -1.0
    if not (np.isfinite(limit) and limit > 0):
        raise ParameterError("MESHPARAM_FTETWILD_TIMEOUT", value, "a positive number of seconds")
    return limit


def _decimate(V: np.ndarray, F: np.ndarray, max_faces: int, name: str):
    """``(V, F)`` decimated to at most ``max_faces`` faces by libigl's shortest-edge collapse."""
    try:
        import igl
    except ImportError:
        raise BackendUnavailableError("decimating the surface before tetrahedralizing needs libigl: "
                                      "pip install libigl (or pass max_faces=None)") from None
    t = time.perf_counter()
    result = igl.decimate(V, F, max_faces)
    U, G = (result[1], result[2]) if len(result) == 5 else (result[0], result[1])  # older bindings: (ok, U, G, J, I)
    U = np.ascontiguousarray(U, dtype=np.float64)
    G = np.ascontiguousarray(G, dtype=np.int64)
    log.info("decimated %s from %d to %d faces (libigl shortest-edge collapse) in %.2f s", name, len(F), len(G),
             time.perf_counter() - t)
    return U, G


def _drop_small_pieces(T: np.ndarray, volumes: np.ndarray, name: str) -> np.ndarray:
    """``T`` without the face-connected pieces apart from the largest, when they are tiny (see
    :data:`MAX_DROPPED_VOLUME_FRACTION`); otherwise ``T`` unchanged (validation then names the defect)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from .validation import face_adjacent_tets

    k = len(T)
    a, b = face_adjacent_tets(T)
    graph = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(k, k)).tocsr()
    count, labels = connected_components(graph, directed=False)
    if count == 1:
        return T
    per_piece = np.bincount(labels, weights=volumes, minlength=count)
    keep = int(np.argmax(per_piece))
    dropped = float(per_piece.sum() - per_piece[keep]) / float(per_piece.sum())
    if dropped > MAX_DROPPED_VOLUME_FRACTION:
        return T
    mask = labels == keep
    log.warning("%s: dropped %d small pieces (%d tets, %.2g%% of the volume) that fTetWild left apart from "
                "the solid", name, count - 1, int(k - mask.sum()), 100.0 * dropped)
    return T[mask]


def _coerce_surface(V, F):
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0 or V.dtype.kind not in "fiu":
        raise MeshParamError(f"tetrahedralize: V must be a non-empty numeric (n, 3) array, got {V.shape} {V.dtype}")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0 or F.dtype.kind not in "iu":
        raise MeshParamError(f"tetrahedralize: F must be a non-empty integer (m, 3) array, got {F.shape} {F.dtype}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if not np.isfinite(V).all():
        raise MeshParamError("tetrahedralize: V has non-finite coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshParamError(f"tetrahedralize: F indices must lie in [0, {len(V) - 1}], got "
                             f"[{F.min()}, {F.max()}]")
    return V, F
