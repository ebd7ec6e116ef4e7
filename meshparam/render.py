"""Pictures of sphere maps: the input surface beside its image on the sphere.

:func:`render_sphere_map` draws, for each map, one row of three panels: the input surface and its
sphere image, both with every face coloured by ``log2`` of its normalised area ratio
``r = (|f(t)| / |f(S)|) / (|t| / |S|)`` (DESIGN.md section 4) and shaded by a headlight, and a
histogram of the angle distortion. The drawing is a painter's algorithm on an orthographic projection
(back faces culled, the rest sorted far to near), done with a single 2-D
:class:`~matplotlib.collections.PolyCollection` per panel: much faster than :mod:`mpl_toolkits.mplot3d`
on 100K faces, and with no global matplotlib state touched (no ``pyplot``, the Agg canvas is
created explicitly).

matplotlib is an optional dependency (``pip install matplotlib``); it is imported on first use.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import write_atomic
from .errors import BackendUnavailableError, MeshParamError
from .geometry import face_areas, face_normals_unnormalized, signed_volume
from .surface.bijectivity import folded_faces
from .surface.metrics import angle_distortion

__all__ = ["render_sphere_map", "matplotlib_available"]

#: Faces drawn per panel at most; above it a random subset of the visible faces is drawn (and the
#: title says so). 60K visible faces draw in about a second with Agg.
MAX_DRAWN_FACES = 60_000

_LIGHT = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])


def matplotlib_available() -> bool:
    """True when matplotlib imports (needed by :func:`render_sphere_map`)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def render_sphere_map(V, F, U, path, *, title: str | None = None, max_faces: int = MAX_DRAWN_FACES,
                      dpi: int = 110, seed: int = 0) -> Path:
    """Write a PNG of a surface and its sphere map(s), faces coloured by log2 of the area ratio.

    Parameters
    ----------
    V : (n, 3) float array
        Input surface vertices.
    F : (m, 3) int array
        Triangles (the orientation decides which faces are culled as back faces).
    U : (n, 3) float array, or dict of str to (n, 3) float array
        Image of ``V`` on the unit sphere, same rows. A dict draws one row of panels per map,
        labelled by its keys (e.g. ``{"conformal": U1, "equiareal": U2}``).
    path : str or os.PathLike
        Output file; must end in ``.png``. Written to a temporary file in the same folder and
        renamed into place.
    title : str, optional
        Figure title; default names the sizes. A note is appended when faces were subsampled.
    max_faces : int
        Visible faces drawn per panel at most; above it a random subset is drawn.
    dpi : int
        Resolution of the PNG (the figure is 13 inches wide).
    seed : int
        Seed of the subsampling (pictures are reproducible).

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    BackendUnavailableError
        matplotlib is not installed.
    MeshParamError
        ``path`` does not end in ``.png``, or the arrays do not fit together.

    Notes
    -----
    The camera keeps the world's +y axis up (the usual convention of OBJ and PLY models) and looks
    along the horizontal direction of least area-weighted spread (so the widest silhouette shows),
    turned by 30 degrees and tilted by 20; the sphere is drawn from the same camera. ``log2 r`` is drawn on a symmetric diverging scale (red: the face's
    image is larger than its share of the area, blue: smaller), clipped at the 98th percentile of
    ``|log2 r|`` of each map.

    Examples
    --------
    >>> U = spherical_area_preserving_map(V, F)                 # doctest: +SKIP
    >>> render_sphere_map(V, F, U, "spot.png", title="spot")    # doctest: +SKIP
    """
    path = Path(path)
    Figure = _figure_class(path)

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    maps = dict(U) if isinstance(U, dict) else {"": U}
    maps = {k: np.asarray(u, dtype=np.float64) for k, u in maps.items()}
    for label, u in maps.items():
        if u.shape != V.shape:
            raise MeshParamError(f"{path.name}: map {label or 'U'} has shape {u.shape}, V has {V.shape}")

    orientation = 1.0 if signed_volume(V, F) >= 0 else -1.0
    R = _camera(V, F)
    Vc = V - _area_centroid(V, F)
    Vc = Vc / max(np.linalg.norm(Vc, axis=1).max(), np.finfo(float).tiny)
    rng = np.random.default_rng(seed)

    rows = len(maps)
    fig = new_figure(Figure, (13, 4.3 * rows + 0.5), dpi)
    top = 1.0 - 0.8 / (4.3 * rows + 0.5)
    grid = fig.add_gridspec(rows, 5, width_ratios=[1.0, 1.0, 0.035, 0.38, 1.05], left=0.02, right=0.98,
                            top=top, bottom=0.1 / rows, wspace=0.08, hspace=0.3)
    subsampled = 0
    a = face_areas(V, F)
    for row, (label, u) in enumerate(maps.items()):
        b = face_areas(u, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            log_r = np.log2((b / b.sum()) / (a / a.sum()))
        log_r = np.nan_to_num(log_r, nan=0.0, posinf=8.0, neginf=-8.0)
        limit = float(max(np.percentile(np.abs(log_r), 98), 1e-3))
        ang = angle_distortion(V, F, u)
        folds = folded_faces(u, F, orientation=orientation).size

        ax_surface = fig.add_subplot(grid[row, 0])
        ax_sphere = fig.add_subplot(grid[row, 1])
        ax_hist = fig.add_subplot(grid[row, 4])
        prefix = f"{label}: " if label else ""
        mappable = None
        for ax, X, what in ((ax_surface, Vc, "input surface"), (ax_sphere, u, "sphere image")):
            mappable, skipped = _draw_mesh(ax, X, F, log_r, R, orientation, limit, max_faces, rng)
            subsampled = max(subsampled, skipped)
            ax.set_title(prefix + what, fontsize=10)
        cbar = fig.colorbar(mappable, cax=fig.add_subplot(grid[row, 2]))
        cbar.set_label(r"$\log_2$ area ratio $r$", fontsize=9)
        cbar.ax.tick_params(labelsize=8)

        ax_hist.hist(ang.ravel(), bins=60, color="#4c72b0")
        ax_hist.set_xlabel("angle distortion (degrees)", fontsize=9)
        ax_hist.set_ylabel("triangle corners", fontsize=9)
        ax_hist.tick_params(labelsize=8)
        ax_hist.set_title(prefix + "angle distortion", fontsize=10)
        stats = (f"angle: mean {ang.mean():.3g}°, SD {ang.std():.3g}°\n"
                 f"area ratio SD {np.std(2.0 ** log_r):.3g}\n"
                 f"folded faces {folds}")
        ax_hist.text(0.97, 0.95, stats, transform=ax_hist.transAxes, ha="right", va="top", fontsize=8.5,
                     bbox=dict(boxstyle="round", facecolor="white", alpha=0.85, edgecolor="#bbbbbb"))

    heading = title if title is not None else f"sphere map of {len(V)} vertices, {len(F)} faces"
    if subsampled:
        heading += f" (drawn: a random {max_faces} of the visible faces per panel)"
    fig.suptitle(heading, fontsize=11)

    write_atomic(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
    return path


def _area_centroid(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    a = face_areas(V, F)
    return (V[F].mean(axis=1) * a[:, None]).sum(axis=0) / max(a.sum(), np.finfo(float).tiny)


def _camera(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Rotation whose rows are the screen's right, up and toward-the-viewer directions.

    Up is the world's +y (the usual convention of OBJ and PLY models); the camera looks along the
    horizontal direction in which the surface is thinnest (widest silhouette), then tilts down a bit.
    """
    a = face_areas(V, F)
    C = V[F].mean(axis=1) - _area_centroid(V, F)
    horizontal = C[:, [0, 2]]
    cov = (horizontal * a[:, None]).T @ horizontal
    _, vecs = np.linalg.eigh(cov)  # ascending spread
    dx, dz = vecs[:, 0]
    depth = np.array([dx, 0.0, dz])
    if depth[np.argmax(np.abs(depth))] < 0:
        depth = -depth
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(up, depth)
    base = np.vstack([right, up, depth])
    tilt = _rotation(np.array([1.0, 0.0, 0.0]), np.radians(20)) @ _rotation(np.array([0.0, 1.0, 0.0]),
                                                                           np.radians(-30))
    return tilt @ base


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _figure_class(path: Path):
    """matplotlib's ``Figure`` for a picture at ``path``; refuses a path not ending in ``.png``."""
    if path.suffix.lower() != ".png":
        raise MeshParamError(f"{path.name}: a picture must be a .png file, got extension {path.suffix!r}")
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise BackendUnavailableError(
            f"{path.name}: drawing a picture needs matplotlib: pip install matplotlib") from None
    return Figure


def new_figure(Figure, figsize, dpi: int):
    """A figure on its own Agg canvas (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def paint_faces(ax, P, F, rgba, orientation, max_faces, rng) -> int:
    """Painter's algorithm on the projected points ``P`` (screen x, y, depth): back faces culled,
    the rest sorted far to near, coloured ``rgba`` (one row per face) shaded by a headlight, one
    PolyCollection; the axes fitted to ``P``. Returns the visible faces left out (above ``max_faces``)."""
    from matplotlib.collections import PolyCollection

    N = orientation * face_normals_unnormalized(P, F)
    length = np.linalg.norm(N, axis=1)
    visible = np.flatnonzero(N[:, 2] > 0)
    skipped = 0
    if visible.size > max_faces:
        skipped = visible.size - max_faces
        visible = np.sort(rng.choice(visible, size=max_faces, replace=False))
    order = visible[np.argsort(P[F[visible], 2].mean(axis=1), kind="stable")]
    shaded = np.array(rgba[order], dtype=np.float64, copy=True)
    lambert = np.clip((N[order] @ _LIGHT) / np.maximum(length[order], np.finfo(float).tiny), 0.0, 1.0)
    shaded[:, :3] *= (0.35 + 0.65 * lambert)[:, None]
    ax.add_collection(PolyCollection(P[F[order]][:, :, :2], facecolors=shaded, edgecolors=shaded, linewidths=0.15,
                                     antialiaseds=False))
    lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
    pad = 0.03 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.axis("off")
    return skipped


def _draw_mesh(ax, X, F, values, R, orientation, limit, max_faces, rng):
    """The surface coloured by ``values`` on a symmetric diverging scale; returns (mappable, skipped)."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    norm = Normalize(-limit, limit)
    cmap = colormaps["RdBu_r"]
    skipped = paint_faces(ax, X @ R.T, F, cmap(norm(values)), orientation, max_faces, rng)
    return ScalarMappable(norm=norm, cmap=cmap), skipped
