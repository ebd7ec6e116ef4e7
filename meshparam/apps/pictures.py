"""Pictures of the applications: a partition's parts in colour, a cut through a hollow shell.

Same drawing technique as :mod:`meshparam.render` (orthographic painter's algorithm with one 2-D
PolyCollection per panel, Agg canvas created explicitly, no pyplot). matplotlib is optional and
imported on first use.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import write_atomic
from ..errors import BackendUnavailableError, MeshParamError
from ..geometry import face_normals_unnormalized
from ..render import _camera, _rotation

__all__ = ["render_partition", "render_shell_section"]

_LIGHT = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])


def _figure(path: Path, size):
    if path.suffix.lower() != ".png":
        raise MeshParamError(f"{path.name}: a picture must be a .png file, got extension {path.suffix!r}")
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise BackendUnavailableError(f"{path.name}: drawing a picture needs matplotlib: pip install matplotlib") \
            from None
    fig = Figure(figsize=size, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def render_partition(surfaces, path, *, title: str | None = None, explode: float = 0.25,
                     max_faces: int = 80_000) -> Path:
    """Write a PNG of the parts of a partition, one colour each, pulled apart, from two sides (Fig. 7.1).

    Parameters
    ----------
    surfaces : list of (V, F)
        Closed, outward-oriented surfaces of the parts.
    path : str or os.PathLike
        Output ``.png`` (written atomically).
    explode : float
        Each part is moved away from the solid's centre by this fraction of its centroid's offset.
    """
    from matplotlib import colormaps
    from matplotlib.collections import PolyCollection

    path = Path(path)
    fig = _figure(path, (12, 5.6))
    allV = np.vstack([V for V, _ in surfaces])
    allF = np.vstack([F + off for (V, F), off in zip(surfaces, np.cumsum([0] + [len(V) for V, _ in surfaces]))])
    centre = allV.mean(axis=0)
    scale = max(float(np.linalg.norm(allV - centre, axis=1).max()), np.finfo(float).tiny)
    colours = colormaps["tab10" if len(surfaces) <= 10 else "tab20"]
    X, F, colour = [], [], []
    offset = 0
    for k, (V, Fk) in enumerate(surfaces):
        shift = explode * (V.mean(axis=0) - centre)
        X.append((V - centre + shift) / scale)
        F.append(Fk + offset)
        colour.append(np.repeat(np.asarray(colours(k % colours.N))[None, :], len(Fk), axis=0))
        offset += len(V)
    X, F, colour = np.vstack(X), np.vstack(F), np.vstack(colour)
    R = _camera(allV, allF)
    flip = _rotation(np.array([0.0, 1.0, 0.0]), np.pi)
    for i, (rot, label) in enumerate(((R, "front"), (R @ flip, "back"))):
        ax = fig.add_subplot(1, 2, i + 1)
        P = X @ rot.T
        N = face_normals_unnormalized(P, F)
        visible = np.flatnonzero(N[:, 2] > 0)
        if visible.size > max_faces:
            visible = np.sort(np.random.default_rng(0).choice(visible, size=max_faces, replace=False))
        order = visible[np.argsort(P[F[visible], 2].mean(axis=1), kind="stable")]
        rgba = colour[order].copy()
        length = np.maximum(np.linalg.norm(N[order], axis=1), np.finfo(float).tiny)
        rgba[:, :3] *= (0.35 + 0.65 * np.clip(N[order] @ _LIGHT / length, 0, 1))[:, None]
        ax.add_collection(PolyCollection(P[F[order]][:, :, :2], facecolors=rgba, edgecolors=rgba, linewidths=0.1,
                                         antialiaseds=False))
        lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(label, fontsize=10)
    fig.suptitle(title or f"{len(surfaces)} parts", fontsize=11)
    write_atomic(path, lambda fh: fig.savefig(fh, format="png"))
    return path


def section_polygons(V, T, normal, offset):
    """Cross-section of tets by the plane ``normal . x = offset``: one triangle or quad per cut tet.

    Returns a list of (k, 2) arrays in the plane's 2-D frame (two unit vectors orthogonal to
    ``normal``).
    """
    normal = np.asarray(normal, dtype=np.float64)
    normal = normal / np.linalg.norm(normal)
    helper = np.eye(3)[np.argmin(np.abs(normal))]
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    d = V @ normal - offset
    D = d[T]
    cut = (D.min(axis=1) < 0) & (D.max(axis=1) > 0)
    Tc, Dc = T[cut], D[cut]
    points = []
    for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
        da, db = Dc[:, a], Dc[:, b]
        crosses = (da < 0) != (db < 0)
        t = np.where(crosses, da / np.where(crosses, da - db, 1.0), np.nan)
        P = V[Tc[:, a]] + t[:, None] * (V[Tc[:, b]] - V[Tc[:, a]])
        points.append(P)
    P = np.stack(points, axis=1)  # (c, 6, 3), NaN where an edge is not crossed
    Q = np.stack([P @ e1, P @ e2], axis=2)
    centre = np.nanmean(Q, axis=1, keepdims=True)
    angle = np.arctan2(Q[:, :, 1] - centre[:, :, 1], Q[:, :, 0] - centre[:, :, 0])
    angle = np.where(np.isnan(angle), np.inf, angle)
    order = np.argsort(angle, axis=1)
    count = np.isfinite(angle).sum(axis=1)
    Qs = np.take_along_axis(Q, order[:, :, None], axis=1)
    return [Qs[i, :count[i]] for i in range(len(Qs))]


def render_shell_section(V, T, path, *, title: str | None = None) -> Path:
    """Write a PNG of three cuts through a shell's tets (planes through its centroid, along x, y, z).

    The wall is filled: its width in each panel is the shell's thickness in that plane.
    """
    from matplotlib.collections import PolyCollection

    path = Path(path)
    fig = _figure(path, (13, 4.8))
    V = np.asarray(V, dtype=np.float64)
    centre = V.mean(axis=0)
    for i, axis in enumerate("xyz"):
        ax = fig.add_subplot(1, 3, i + 1)
        normal = np.eye(3)[i]
        polys = section_polygons(V, T, normal, float(centre[i]))
        if polys:
            ax.add_collection(PolyCollection(polys, facecolors="#4c72b0", edgecolors="#4c72b0", linewidths=0.2))
            allp = np.vstack(polys)
            lo, hi = allp.min(axis=0), allp.max(axis=0)
            pad = 0.05 * float((hi - lo).max())
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"cut {axis} = {centre[i]:.4g}", fontsize=10)
    fig.suptitle(title or "hollow shell, cross-sections", fontsize=11)
    write_atomic(path, lambda fh: fig.savefig(fh, format="png"))
    return path
