"""OpenCL kernels against their NumPy twins (issue 4), the gather assembly, and backend selection.

Every kernel is run on every OpenCL device with float64 (PoCL's CPU device on CI) and compared with
its twin in :mod:`meshparam.backends.numpy_backend` at 1e-12 (relative to the largest value of the
element, or of the array for assembled data), on real meshes and on degenerate elements built here.
The twins are checked to be the library's own numbers.
"""
from __future__ import annotations

import inspect
import os
import re
from importlib import resources

import numpy as np
import pytest
from conftest import MESHES, icosphere
from tetmeshes import TET_MESHES, cube_grid

from meshparam import backends
from meshparam.backends import gather, get_backend, numpy_backend
from meshparam.errors import BackendUnavailableError, MeshParamError
from meshparam.geometry import face_areas
from meshparam.solid.bijectivity import tet_volume_metrics
from meshparam.solid.laplacian import (
    TetLaplacianPattern,
    tet_cotangent_edge_weights,
    tet_stretch_edge_weights,
    tet_volumes,
    volumetric_laplacian,
    volumetric_stretch_laplacian,
)
from meshparam.surface.laplacian import (
    COT_CLAMP,
    LaplacianPattern,
    cotangent_corner_weights,
    cotangent_laplacian,
    stretch_corner_weights,
    stretch_laplacian,
)

RTOL = 1e-12


# ------------------------------------------------------------------------------------ devices
def _devices():
    try:
        from meshparam.backends.opencl_backend import opencl_devices

        return opencl_devices()
    except BackendUnavailableError:
        return []


DEVICES = _devices()
NO_DEVICE = "no OpenCL device with float64 (install PoCL: pip install pocl-binary-distribution)"


def _device_params():
    if not DEVICES:
        return [pytest.param(None, marks=pytest.mark.skip(reason=NO_DEVICE), id="no-opencl")]
    return [pytest.param(d, id=f"{d.platform.name.strip()}:{d.name.strip()}".replace(" ", "_"))
            for d in DEVICES]


@pytest.fixture(params=_device_params())
def cl_backend(request):
    return get_backend("opencl", device=request.param)


def test_ci_has_an_opencl_device():
    """CI installs PoCL (scripts/setup.sh): there the device tests below must run, not skip."""
    if not os.environ.get("CI"):
        pytest.skip("not on CI")
    assert DEVICES, NO_DEVICE


# ------------------------------------------------------------------------------------ meshes
def _sphere_map(V):
    """A smooth, non-conformal map of the surface onto the unit sphere."""
    X = V - V.mean(axis=0)
    X = X + 0.2 * np.column_stack([np.sin(2 * X[:, 1]), np.cos(X[:, 2]), np.sin(X[:, 0])]) * np.ptp(X)
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def _smooth_map(V):
    return V + 0.05 * np.column_stack([np.sin(2 * V[:, 1]), np.cos(3 * V[:, 2]), np.sin(V[:, 0] * V[:, 1])])


def _surface(name):
    if name == "icosphere3":
        return icosphere(3)
    from meshparam.surface.io import read_surface

    path = MESHES / name
    if not path.exists():
        pytest.skip(f"shared mesh {name} not available at {path}")
    V, F = read_surface(path)
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)


def _tets(name):
    if name == "cube6":
        return cube_grid(6)
    if name == "jitter_cube":
        V, T = cube_grid(5)
        interior = np.all((V > 1e-9) & (V < 1 - 1e-9), axis=1)
        rng = np.random.default_rng(3)
        return V + 0.08 * rng.uniform(-1, 1, V.shape) * interior[:, None], T
    from meshparam.solid.io import read_tet_mesh

    path = TET_MESHES / name
    if not path.exists():
        pytest.skip(f"shared tet mesh {name} not available at {path}")
    V, T = read_tet_mesh(path)
    return np.asarray(V, dtype=np.float64), np.asarray(T, dtype=np.int64)


SURFACES = ["spot.obj", "bunny_7k.off", "icosphere3"]
TETS = ["spot_tet.mesh", "octopus_low_tet.mesh", "cube6", "jitter_cube"]


def degenerate_faces():
    """Faces 0-1 regular, 2 zero-area (collinear), 3 repeated vertex, 4 a 1e-3 degree sliver (cot
    5.7e4 > COT_CLAMP), 5 an obtuse face, 6 a needle whose cotangents stay below the clamp."""
    eps = np.tan(np.radians(1e-3))
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.3],   # 0-3
                  [2, 0, 0], [3, 0, 0],                          # 4-5: collinear with 0, 1
                  [10, 0, 0], [10.5, 0.5 * eps, 0],              # 6-7: sliver with 5
                  [0.5, 0.1, 0], [0.5, 1e-3, 0]], dtype=float)   # 8-9
    F = np.array([[0, 1, 2], [1, 3, 2], [0, 1, 4], [1, 1, 3], [5, 6, 7], [0, 1, 8], [0, 1, 9]],
                 dtype=np.int64)
    return V, F


def degenerate_tets():
    """Tets 0-1 regular, 2 flat (coplanar), 3 two coincident corners, 4 a sliver (cot > clamp),
    5 inverted (negative volume), 6 a needle."""
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1],  # 0-4
                  [0.3, 0.3, 0],                                       # 5: in the plane z = 0
                  [1, 1, 1e-7], [0.5, 0.5, 0],                         # 6-7: sliver over 0,1,2
                  [0, 0, 40]], dtype=float)                            # 8: needle apex
    T = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [0, 1, 2, 5], [0, 1, 1, 3], [0, 1, 6, 2],
                  [0, 2, 1, 3], [0, 1, 2, 8]], dtype=np.int64)
    return V, T


# ------------------------------------------------------------------------------------ helpers
def assert_parity(got, want, rtol=RTOL):
    """Same non-finite entries; finite ones within ``rtol`` of the largest |value| of their row."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape and got.dtype == want.dtype
    finite = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), finite)
    np.testing.assert_array_equal(got[~finite], want[~finite])  # inf stays inf, NaN stays NaN
    w = np.where(finite, want, 0.0)
    g = np.where(finite, got, 0.0)
    scale = np.abs(w).max(axis=-1, keepdims=True) if w.ndim > 1 else np.abs(w)
    bad = np.abs(g - w) > rtol * scale
    assert not bad.any(), (f"{int(bad.sum())} entries differ, worst {np.abs(g - w).max():.3g} at "
                           f"scale {float(np.max(scale)):.3g}")


def assert_data_parity(got, want, rtol=RTOL):
    """Assembled CSC data: within ``rtol`` of the largest entry (sums of many terms cancel)."""
    assert got.shape == want.shape
    assert np.abs(got - want).max(initial=0.0) <= rtol * np.abs(want).max(initial=0.0)


def kernel_parity(backend, name, *args):
    """Run kernel ``name`` and its twin on the same arguments (the last one the output's shape)."""
    *inputs, shape = args
    want = getattr(numpy_backend, name)(*inputs, np.full(shape, -7.0))
    got = backend.call(name, *inputs, np.full(shape, -7.0))
    assert_parity(got, want)
    return got, want


# ------------------------------------------------------------------------------------ structure
def _kernel_signatures():
    out = {}
    root = resources.files("meshparam.kernels")
    for name in ("triangle.cl", "tetrahedron.cl", "gather.cl"):
        text = (root / name).read_text()
        for m in re.finditer(r"__kernel\s+void\s+(\w+)\s*\(([^)]*)\)", text):
            args = [re.findall(r"(\w+)\s*$", a.strip())[0] for a in m.group(2).split(",")]
            out[m.group(1)] = args
    return out


def test_every_kernel_has_a_twin_of_the_same_name_and_arguments():
    sigs = _kernel_signatures()
    assert set(sigs) == {"face_areas", "face_cotangent_weights", "face_stretch_weights",
                         "tet_volumes", "tet_cotangent_edge_weights", "tet_stretch_edge_weights",
                         "tet_stretch_factors", "gather_signed_sums"}
    for name, args in sigs.items():
        twin = getattr(numpy_backend, name)
        assert list(inspect.signature(twin).parameters) == args, name
    from meshparam.backends.opencl_backend import KERNEL_FILES

    assert set(KERNEL_FILES) == set(sigs)


def test_kernel_sources_are_package_data_and_enable_fp64():
    from meshparam.backends.opencl_backend import kernel_source

    header = resources.files("meshparam.kernels").joinpath("common.h").read_text()
    assert "cl_khr_fp64 : enable" in header
    for name in ("triangle.cl", "tetrahedron.cl", "gather.cl"):
        src = kernel_source(name)
        assert "#include" not in src and "cl_khr_fp64" in src


# ------------------------------------------------------------------------------------ twins = library
@pytest.mark.parametrize("name", SURFACES)
def test_surface_twins_are_the_library(name):
    V, F = _surface(name)
    U = _sphere_map(V)
    m = len(F)
    np.testing.assert_array_equal(numpy_backend.face_areas(m, V, F), face_areas(V, F))
    np.testing.assert_array_equal(numpy_backend.face_cotangent_weights(m, V, F, COT_CLAMP),
                                  cotangent_corner_weights(V, F))
    np.testing.assert_array_equal(numpy_backend.face_stretch_weights(m, V, F, U, COT_CLAMP),
                                  stretch_corner_weights(V, F, U))


@pytest.mark.parametrize("name", TETS)
def test_tet_twins_are_the_library(name):
    V, T = _tets(name)
    U = _smooth_map(V)
    k = len(T)
    np.testing.assert_array_equal(numpy_backend.tet_volumes(k, V, T), tet_volumes(V, T))
    np.testing.assert_array_equal(numpy_backend.tet_cotangent_edge_weights(k, V, T, COT_CLAMP),
                                  tet_cotangent_edge_weights(V, T))
    np.testing.assert_array_equal(numpy_backend.tet_stretch_edge_weights(k, V, T, U, COT_CLAMP),
                                  tet_stretch_edge_weights(V, T, U))
    vs, vf = np.abs(tet_volumes(V, T)), np.abs(tet_volumes(U, T))
    sigma = numpy_backend.tet_stretch_factors(k, V, T, U, vs.sum(), vf.sum())
    np.testing.assert_array_equal(sigma, (vs / vs.sum()) / (vf / vf.sum()))
    s = get_backend("numpy").tet_stretch_factors(V, T, U)
    assert np.percentile(s, 50) == pytest.approx(tet_volume_metrics(V, T, U)["sigma_p50"])


def test_gather_twin_matches_bincount():
    rng = np.random.default_rng(0)
    targets = rng.integers(0, 50, 400)
    src = rng.integers(0, 100, 400)
    neg = rng.random(400) < 0.5
    values = rng.standard_normal(100)
    stage = gather.gather_stage(targets, src, neg, 50, 100)
    got = numpy_backend.gather_signed_sums(50, stage.offsets, stage.sources, values)
    want = np.bincount(targets, weights=np.where(neg, -values[src], values[src]), minlength=50)
    np.testing.assert_array_equal(got, want)  # same order of summation


# ------------------------------------------------------------------------------------ kernel parity
@pytest.mark.parametrize("name", SURFACES)
def test_surface_kernels_match_twins(cl_backend, name):
    V, F = _surface(name)
    U = _sphere_map(V)
    m = len(F)
    kernel_parity(cl_backend, "face_areas", m, V, F, (m,))
    kernel_parity(cl_backend, "face_cotangent_weights", m, V, F, COT_CLAMP, (m, 3))
    kernel_parity(cl_backend, "face_stretch_weights", m, V, F, U, COT_CLAMP, (m, 3))
    kernel_parity(cl_backend, "face_cotangent_weights", m, V, F, 2.0, (m, 3))  # clamp bites often
    assert_parity(cl_backend.face_stretch_weights(V, F, U), stretch_corner_weights(V, F, U))


@pytest.mark.parametrize("name", TETS)
def test_tet_kernels_match_twins(cl_backend, name):
    V, T = _tets(name)
    U = _smooth_map(V)
    k = len(T)
    kernel_parity(cl_backend, "tet_volumes", k, V, T, (k,))
    kernel_parity(cl_backend, "tet_cotangent_edge_weights", k, V, T, COT_CLAMP, (k, 6))
    kernel_parity(cl_backend, "tet_stretch_edge_weights", k, V, T, U, COT_CLAMP, (k, 6))
    kernel_parity(cl_backend, "tet_cotangent_edge_weights", k, V, T, 1.0, (k, 6))  # clamp bites
    kernel_parity(cl_backend, "tet_stretch_factors", k, V, T, U, 2.5, 0.5, (k,))
    assert_parity(cl_backend.tet_stretch_factors(V, T, U),
                  get_backend("numpy").tet_stretch_factors(V, T, U))
    assert_parity(cl_backend.tet_stretch_edge_weights(V, T, U), tet_stretch_edge_weights(V, T, U))


def test_degenerate_faces(cl_backend):
    V, F = degenerate_faces()
    m = len(F)
    got, _ = kernel_parity(cl_backend, "face_cotangent_weights", m, V, F, COT_CLAMP, (m, 3))
    np.testing.assert_array_equal(got[2:4], 0.0)  # zero area: zero weights
    assert np.abs(2 * got[4]).max() == pytest.approx(COT_CLAMP, rel=1e-12)  # sliver: scaled to clamp
    assert np.all(np.abs(2 * got[6]) < COT_CLAMP) and np.abs(2 * got[6]).max() > 100
    assert got[5].min() < 0  # obtuse: a negative weight survives
    kernel_parity(cl_backend, "face_areas", m, V, F, (m,))
    # a degenerate image face: zero weights; a zero-area source face: the library divides by 0
    U = V.copy()
    U[3] = [1.0, 0.0, 0.0]  # face 1 -> collinear image
    with np.errstate(divide="ignore", invalid="ignore"):
        got, want = kernel_parity(cl_backend, "face_stretch_weights", m, V, F, U, COT_CLAMP, (m, 3))
        np.testing.assert_array_equal(got[1], 0.0)
        Vd = V.copy()
        Vd[3] = Vd[1]  # face 1 -> zero source area, finite image
        kernel_parity(cl_backend, "face_stretch_weights", m, Vd, F, V, COT_CLAMP, (m, 3))


def test_degenerate_tets(cl_backend):
    V, T = degenerate_tets()
    k = len(T)
    got, _ = kernel_parity(cl_backend, "tet_cotangent_edge_weights", k, V, T, COT_CLAMP, (k, 6))
    np.testing.assert_array_equal(got[2:4], 0.0)  # flat and collapsed tets
    unclamped = tet_cotangent_edge_weights(V, T, clamp=np.inf)[4]
    np.testing.assert_allclose(got[4], unclamped * (np.abs(got[4]).max() / np.abs(unclamped).max()))
    assert 0 < np.abs(got[4]).max() < 1e-2 * np.abs(unclamped).max()  # the sliver: scaled, not dropped
    np.testing.assert_array_equal(got[5], tet_cotangent_edge_weights(V, T)[0])  # orientation-free
    vol, _ = kernel_parity(cl_backend, "tet_volumes", k, V, T, (k,))
    assert vol[5] < 0 < vol[0] and vol[2] == 0
    U = _smooth_map(V)
    U[5] = U[0] + 1e-9 * (U[5] - U[0])  # tet 2 collapses further, others move
    kernel_parity(cl_backend, "tet_stretch_edge_weights", k, V, T, U, COT_CLAMP, (k, 6))
    Uf = V.copy()
    Uf[4] = [0.5, 0.5, 0.0]  # tet 1's image is flat
    flat, _ = kernel_parity(cl_backend, "tet_stretch_edge_weights", k, V, T, Uf, COT_CLAMP, (k, 6))
    np.testing.assert_array_equal(flat[1], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s, _ = kernel_parity(cl_backend, "tet_stretch_factors", k, V, T, Uf, 1.0, 1.0, (k,))
    assert s[1] == np.inf and np.isnan(s).sum() == 0


# ------------------------------------------------------------------------------------ assembly
@pytest.mark.parametrize("name", SURFACES)
def test_surface_assembly(cl_backend, name):
    V, F = _surface(name)
    U = _sphere_map(V)
    pattern = LaplacianPattern(F, len(V))
    prepared = gather.prepare_pattern(pattern)
    assert gather.prepare_pattern(pattern) is prepared  # cached per pattern
    w = stretch_corner_weights(V, F, U)
    want = pattern.assemble_data(w)
    stage = prepared.stages[0]
    n = stage.n_out
    twin = numpy_backend.gather_signed_sums(n, stage.offsets, stage.sources, w.ravel())
    np.testing.assert_array_equal(twin, want)  # same summation order as np.bincount
    kernel_parity(cl_backend, "gather_signed_sums", n, stage.offsets, stage.sources, w.ravel(), (n,))
    assert_data_parity(cl_backend.assemble_data(pattern, w), want)
    assert_data_parity(cl_backend.surface_stretch_laplacian_data(pattern, V, F, U),
                       stretch_laplacian(V, F, U, pattern=pattern).data)
    assert_data_parity(cl_backend.surface_laplacian_data(pattern, V, F),
                       cotangent_laplacian(V, F, pattern=pattern).data)
    L = pattern.matrix(cl_backend.surface_stretch_laplacian_data(pattern, V, F, U))
    assert np.abs(L @ np.ones(len(V))).max() < 1e-10 * np.abs(L.data).max()


@pytest.mark.parametrize("name", TETS)
def test_tet_assembly(cl_backend, name):
    V, T = _tets(name)
    U = _smooth_map(V)
    pattern = TetLaplacianPattern(T, len(V))
    prepared = gather.prepare_pattern(pattern)
    w = tet_stretch_edge_weights(V, T, U)
    want = pattern.assemble_data(w)
    values = w.ravel()
    for stage in prepared.stages:  # each gather stage: kernel vs twin
        values, _ = kernel_parity(cl_backend, "gather_signed_sums", stage.n_out, stage.offsets,
                                  stage.sources, values, (stage.n_out,))
    assert_data_parity(values, want)
    assert_data_parity(get_backend("numpy").assemble_data(prepared, w), want)
    assert_data_parity(cl_backend.assemble_data(pattern, w), want)
    assert_data_parity(cl_backend.tet_stretch_laplacian_data(pattern, V, T, U),
                       volumetric_stretch_laplacian(V, T, U, pattern=pattern).data)
    assert_data_parity(cl_backend.tet_laplacian_data(pattern, V, T),
                       volumetric_laplacian(V, T, pattern=pattern).data)


def test_degenerate_assembly(cl_backend):
    V, T = degenerate_tets()
    pattern = TetLaplacianPattern(T, len(V) + 1)  # an unreferenced vertex: explicit zero diagonal
    Vx = np.vstack([V, [5.0, 5.0, 5.0]])
    got = cl_backend.tet_laplacian_data(pattern, Vx, T)
    assert_data_parity(got, volumetric_laplacian(Vx, T, pattern=pattern).data)
    Vs, F = degenerate_faces()
    sp = LaplacianPattern(F, len(Vs))
    assert_data_parity(cl_backend.surface_laplacian_data(sp, Vs, F),
                       cotangent_laplacian(Vs, F, pattern=sp).data)


def test_int64_gather_lists(cl_backend):
    """The kernel built with GATHER_INDEX=long (patterns past 2**31 entries) gives the same sums."""
    V, T = cube_grid(3)
    pattern = TetLaplacianPattern(T, len(V))
    w = tet_cotangent_edge_weights(V, T)
    values = w.ravel()
    for stage in gather.prepare_pattern(pattern).stages:
        values, _ = kernel_parity(cl_backend, "gather_signed_sums", stage.n_out,
                                  stage.offsets.astype(np.int64), stage.sources.astype(np.int64),
                                  values, (stage.n_out,))
    assert_data_parity(values, pattern.assemble_data(w))


def test_planar_image_and_empty_mesh(cl_backend):
    V, F = icosphere(1)
    U2 = V[:, :2] * 0.5
    pattern = LaplacianPattern(F, len(V))
    assert_data_parity(cl_backend.surface_stretch_laplacian_data(pattern, V, F, U2),
                       stretch_laplacian(V, F, U2, pattern=pattern).data)
    V0, T0 = np.zeros((4, 3)), np.zeros((0, 4), dtype=np.int64)
    assert cl_backend.tet_stretch_edge_weights(V0, T0, V0).shape == (0, 6)
    assert cl_backend.face_areas(V0, np.zeros((0, 3), dtype=np.int64)).shape == (0,)


@pytest.mark.parametrize("backend_name", ["numpy", "opencl"])
def test_inputs_checked_before_launch(backend_name):
    if backend_name == "opencl" and not DEVICES:
        pytest.skip(NO_DEVICE)
    b = get_backend(backend_name)
    V, T = cube_grid(2)
    bad = T.copy()
    bad[0, 0] = len(V)
    with pytest.raises(MeshParamError, match="out of range"):
        b.tet_volumes(V, bad)
    with pytest.raises(MeshParamError, match=r"shape \(n, 3\)"):
        b.tet_stretch_edge_weights(V, T, V[:, :2])
    other = TetLaplacianPattern(T[:-1], len(V))
    with pytest.raises(MeshParamError, match="pattern was built"):
        b.tet_stretch_laplacian_data(other, V, T, V)
    with pytest.raises(MeshParamError, match="surface pattern"):
        b.tet_laplacian_data(LaplacianPattern(np.array([[0, 1, 2]]), len(V)), V, T)


# ------------------------------------------------------------------------------------ selection
def test_numpy_backend_and_describe():
    b = get_backend("numpy")
    assert b.name == "numpy" and b is get_backend("numpy")
    d = backends.describe(b)
    assert d["backend"] == "numpy" and d["float64"] and "NumPy" in d["platform"]


def test_opencl_describe(cl_backend):
    d = backends.describe(cl_backend)
    assert d["backend"] == "opencl" and d["float64"] is True
    assert d["device"] and d["platform"] and d["compute_units"] >= 1
    assert cl_backend is get_backend("opencl", device=cl_backend.device)


def test_opencl_without_device_raises(monkeypatch):
    from meshparam.backends import opencl_backend

    monkeypatch.setattr(opencl_backend, "opencl_devices", lambda fp64=True: [])
    with pytest.raises(BackendUnavailableError, match="pocl-binary-distribution") as err:
        get_backend("opencl")
    assert err.value.exit_code == 4
    assert get_backend("auto") is get_backend("numpy")
    assert not backends.opencl_available() and backends.available_backends() == ["numpy"]


def test_opencl_without_pyopencl_raises(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyopencl", None)  # import pyopencl -> ImportError
    with pytest.raises(BackendUnavailableError, match="pyopencl is not installed"):
        get_backend("opencl")
    assert get_backend("auto").name == "numpy"


def test_device_without_fp64_is_refused(monkeypatch):
    from meshparam.backends import opencl_backend

    class FakeDevice:
        name, extensions, double_fp_config, platform = "fp32-only", "cl_khr_icd", 0, None

    monkeypatch.setattr(opencl_backend, "opencl_devices",
                        lambda fp64=True: [] if fp64 else [FakeDevice()])
    monkeypatch.setattr(opencl_backend, "_device_label", lambda p, d: d.name)
    with pytest.raises(BackendUnavailableError, match="float64"):
        opencl_backend.select_device()


def test_env_var_overrides_auto(monkeypatch):
    monkeypatch.setenv("MESHPARAM_BACKEND", "numpy")
    assert get_backend().name == "numpy" and get_backend("auto").name == "numpy"
    monkeypatch.setenv("MESHPARAM_BACKEND", "bogus")
    with pytest.raises(MeshParamError, match="MESHPARAM_BACKEND"):
        get_backend()
    assert get_backend("numpy").name == "numpy"  # an explicit choice wins over the variable
    with pytest.raises(MeshParamError, match="backend must be one of"):
        get_backend("cuda")
    from meshparam.backends import opencl_backend

    monkeypatch.setenv("MESHPARAM_BACKEND", "opencl")
    monkeypatch.setattr(opencl_backend, "opencl_devices", lambda fp64=True: [])
    with pytest.raises(BackendUnavailableError):
        get_backend()


def test_env_var_selects_opencl(monkeypatch):
    if not DEVICES:
        pytest.skip(NO_DEVICE)
    monkeypatch.setenv("MESHPARAM_BACKEND", "opencl")
    assert get_backend().name == "opencl"
    assert get_backend(n_elements=10).name == "opencl"  # forced: no size rule
    monkeypatch.setenv("MESHPARAM_OPENCL_DEVICE", DEVICES[0].name.strip()[:8])
    assert get_backend().device == DEVICES[0]
    monkeypatch.setenv("MESHPARAM_OPENCL_DEVICE", "no such device")
    with pytest.raises(BackendUnavailableError, match="no device matches"):
        get_backend()


def test_auto_rule(monkeypatch):
    monkeypatch.delenv("MESHPARAM_BACKEND", raising=False)
    monkeypatch.delenv("MESHPARAM_OPENCL_DEVICE", raising=False)
    assert get_backend("auto", n_elements=backends.AUTO_MIN_ELEMENTS - 1).name == "numpy"
    big = get_backend("auto", n_elements=backends.AUTO_MIN_ELEMENTS)
    assert big.name == ("opencl" if DEVICES else "numpy")
