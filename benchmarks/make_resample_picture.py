"""docs/resample_spot.png: spot, and spot resampled at icosphere levels 3 and 5 through its equiareal map.

    .venv/bin/python benchmarks/make_resample_picture.py
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from meshparam import spherical_area_preserving_map
from meshparam.render import paint_faces
from meshparam.surface.io import read_surface
from meshparam.surface.resample import icosphere, resample_surface

ROOT = Path(__file__).resolve().parents[1]


def _view(yaw: float, pitch: float) -> np.ndarray:
    ca, sa, cb, sb = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    return np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]]) @ np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V, F = read_surface(ROOT / "meshparam" / "data" / "spot.obj")
    U = spherical_area_preserving_map(V, F)
    panels = [(V, F, f"spot: {len(F)} faces (input)")]
    for level in (3, 5):
        P, G = icosphere(level)
        panels.append((resample_surface(V, F, U, P)[0], G, f"resampled at icosphere level {level}: {len(G)} faces"))
    fig = plt.figure(figsize=(12, 4.2), dpi=100)
    R, light = _view(-0.9, 0.35), np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    for i, (X, G, title) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1)
        C = X @ R.T
        n = np.cross(C[G[:, 1]] - C[G[:, 0]], C[G[:, 2]] - C[G[:, 0]])
        shade = 0.35 + 0.65 * np.clip((n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-300)) @ light, 0, 1)
        paint_faces(ax, C, G, np.column_stack([0.55 * shade, 0.7 * shade, 0.9 * shade, np.ones(len(G))]), 1.0,
                    100_000, np.random.default_rng(0))
        ax.set_title(title, fontsize=9)
    fig.savefig(ROOT / "docs" / "resample_spot.png", bbox_inches="tight")


if __name__ == "__main__":
    main()
