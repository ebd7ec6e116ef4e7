"""Shared fixtures: synthetic meshes built here (no files) and the shared dev-mesh folder.

The real meshes users feed this program live in ``../shared/meshes`` (beside the repository, as in
CI); every test that reads one resolves it through :data:`MESHES` / :data:`TET_MESHES`. Outside CI a
missing folder skips those tests; under CI (``CI`` set) it is an error, so a run cannot pass by
skipping every real-mesh test.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
TET_MESHES = MESHES / "tet"
needs_meshes = pytest.mark.skipif(not MESHES.is_dir(), reason=f"test meshes not found at {MESHES}")


def pytest_sessionstart(session):
    if os.environ.get("CI") and not MESHES.is_dir():
        raise pytest.UsageError(f"CI run without the shared dev meshes at {MESHES}: every test that reads a "
                                f"real mesh would be skipped")


def icosphere(level: int = 3):
    """Unit icosphere: the icosahedron subdivided ``level`` times, vertices projected to r = 1
    (:func:`meshparam.surface.resample.icosphere`, whose properties tests/test_resample.py checks)."""
    from meshparam.surface.resample import icosphere as _icosphere

    return _icosphere(level)


def load(name: str):
    from meshparam.surface.io import read_surface

    path = MESHES / name
    if not path.exists():
        pytest.skip(f"shared mesh {name} not available")
    return read_surface(path)


@pytest.fixture
def ico3():
    return icosphere(3)
