"""Shared fixtures: synthetic meshes built here (no files) and the shared dev-mesh folder.

The real meshes users feed this program live in ``../shared/meshes`` (beside the repository, as in
CI); every test that reads one resolves it through :data:`MESHES` / :data:`TET_MESHES`. Outside CI a
missing folder skips those tests; under CI (``CI`` set) it is an error, so a run cannot pass by
skipping every real-mesh test.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
TET_MESHES = MESHES / "tet"
needs_meshes = pytest.mark.skipif(not MESHES.is_dir(), reason=f"test meshes not found at {MESHES}")


def pytest_sessionstart(session):
    if os.environ.get("CI") and not MESHES.is_dir():
        raise pytest.UsageError(f"CI run without the shared dev meshes at {MESHES}: every test that reads a "
                                f"real mesh would be skipped")


def icosphere(level: int = 3):
    """Unit icosphere: the icosahedron subdivided ``level`` times, vertices projected to r = 1."""
    t = (1.0 + 5 ** 0.5) / 2.0
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(level):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.ravel()
        mid = V[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = F.shape[0]
        e01, e12, e20 = (inv[:m] + len(V), inv[m:2 * m] + len(V), inv[2 * m:] + len(V))
        V = np.vstack([V, mid])
        F = np.vstack([np.column_stack([F[:, 0], e01, e20]), np.column_stack([F[:, 1], e12, e01]),
                       np.column_stack([F[:, 2], e20, e12]), np.column_stack([e01, e12, e20])])
    return V, F


def load(name: str):
    from meshparam.io import read_surface

    path = MESHES / name
    if not path.exists():
        pytest.skip(f"shared mesh {name} not available")
    return read_surface(path)


@pytest.fixture
def ico3():
    return icosphere(3)
