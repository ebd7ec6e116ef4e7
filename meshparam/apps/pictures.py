"""Pictures of the applications: a partition's parts in colour, a cut through a hollow shell.

Same drawing technique as :mod:`meshparam.render` (orthographic painter's algorithm with one 2-D
PolyCollection per panel, Agg canvas created explicitly, no pyplot). matplotlib is optional and
imported on first use.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import write_atomic
from ..render import _camera, _figure_class, _rotation, new_figure, paint_faces

__all__ = ["render_partition", "render_shell_section"]


def explode_offsets(surfaces, explode: float) -> list:
    """Each part's move in an exploded view: ``explode`` times the solid's radius, along the direction from
    the centre of all the parts' vertices to the part's centroid (none for a part centred there)."""
    allV = np.vstack([V for V, _ in surfaces])
    centre = allV.mean(axis=0)
    scale = max(float(np.linalg.norm(allV - centre, axis=1).max()), np.finfo(float).tiny)
    moves = []
    for V, _ in surfaces:
        d = V.mean(axis=0) - centre
        norm = float(np.linalg.norm(d))
        moves.append(explode * scale * d / norm if norm > 1e-12 * scale else np.zeros(3))
    return moves


def render_partition(surfaces, path, *, title: str | None = None, explode: float = 0.9,
                     max_faces: int = 80_000, shares=None) -> Path:
    """Write a PNG of the parts of a partition, one colour each, pulled apart, from two sides (Fig. 7.1).

    Parameters
    ----------
    surfaces : list of (V, F)
        Closed, outward-oriented surfaces of the parts.
    path : str or os.PathLike
        Output ``.png`` (written atomically).
    explode : float
        Each part is moved away from the solid's centre, along the direction of its centroid, by this
        fraction of the solid's radius (the same distance for every part: parts whose centroids lie
        near the centre are pulled apart as far as the others).
    shares : sequence of float, optional
        Each part's share of the volume, written beside it (with its index).
    """
    from matplotlib import colormaps

    path = Path(path)
    fig = new_figure(_figure_class(path), (12, 5.6), 110)
    allV = np.vstack([V for V, _ in surfaces])
    offsets = np.cumsum([0] + [len(V) for V, _ in surfaces])
    allF = np.vstack([F + off for (_, F), off in zip(surfaces, offsets)])
    centre = allV.mean(axis=0)
    scale = max(float(np.linalg.norm(allV - centre, axis=1).max()), np.finfo(float).tiny)
    colours = colormaps["tab10" if len(surfaces) <= 10 else "tab20"]
    moves = explode_offsets(surfaces, explode)
    X = np.vstack([(V - centre + m) / scale for (V, _), m in zip(surfaces, moves)])
    labels = [(V.mean(axis=0) - centre + m) / scale for (V, _), m in zip(surfaces, moves)]
    rgba = np.vstack([np.repeat(np.asarray(colours(k % colours.N))[None, :], len(F), axis=0)
                      for k, (_, F) in enumerate(surfaces)])
    R = _camera(allV, allF)
    flip = _rotation(np.array([0.0, 1.0, 0.0]), np.pi)
    rng = np.random.default_rng(0)
    for i, (rot, label) in enumerate(((R, "front"), (R @ flip, "back"))):
        ax = fig.add_subplot(1, 2, i + 1)
        paint_faces(ax, X @ rot.T, allF, rgba, 1.0, max_faces, rng)
        ax.set_title(label, fontsize=10)
        if shares is not None:
            for k, (c, share) in enumerate(zip(labels, shares)):
                p = rot @ c
                ax.annotate(f"{k}: {100 * share:.2f}%", (p[0], p[1]), fontsize=8, ha="center", va="center",
                            color="black", bbox=dict(boxstyle="round,pad=0.2", fc="white", ec=colours(k % colours.N),
                                                     alpha=0.85))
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
    fig = new_figure(_figure_class(path), (13, 4.8), 110)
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
