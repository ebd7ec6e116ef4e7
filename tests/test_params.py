"""One specification of the options' ranges (meshparam.params): API, filters and command line (issue 15, items 6, 9)."""
from __future__ import annotations

import re
import time

import numpy as np
import pytest
from tetmeshes import cube_grid

import meshparam as mp
from meshparam.cli import main
from meshparam.errors import MeshParamError, ParameterError
from meshparam.params import MAX_PARTS, SPECS, check_options, option_range
from meshparam.solid.io import write_tet_mesh

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


@pytest.mark.parametrize("function, options, match", [
    (mp.spherical_conformal_map, {"max_iterations": -1}, r"max_iterations=-1: expected an integer in \[1, 1000\]"),
    (mp.spherical_conformal_map, {"radius": 0}, r"radius=0: expected a finite number in \(0, inf\)"),
    (mp.spherical_conformal_map, {"mobius": "areaa"}, r"mobius='areaa': expected one of 'area', 'angle', 'none'"),
    (mp.spherical_conformal_map, {"tolerance": float("nan")}, r"tolerance=nan"),
    (mp.spherical_conformal_map, {"max_iterations": 2.5}, r"max_iterations=2.5: expected an integer"),
    (mp.spherical_conformal_map, {"repair": "yes"}, r"repair='yes': expected True or False"),
    (mp.spherical_conformal_map, {"solver": "amg"}, r"solver='amg'"),
    (mp.spherical_area_preserving_map, {"method": "papers"}, r"method='papers'"),
    (mp.spherical_area_preserving_map, {"sem_iterations_max": 10**9}, r"sem_iterations_max=1000000000: .*1000\]"),
    (mp.spherical_area_preserving_map, {"regularization": -1.0}, r"regularization=-1.0: .*\[0, inf\)"),
])
def test_surface_map_options_are_checked_before_any_work(function, options, match):
    with pytest.raises(ParameterError, match=match) as info:
        function(TETRA_V, TETRA_F, **options)
    assert isinstance(info.value, MeshParamError) and info.value.exit_code == 2
    assert info.value.option == next(iter(options))


@pytest.mark.parametrize("options, match", [
    ({"lbfgs_iterations": 10**6}, r"lbfgs_iterations=1000000: expected an integer in \[0, 10000\] \(or None\)"),
    ({"max_iterations": -3}, r"max_iterations=-3"),
    ({"method": "quick"}, r"method='quick'"),
    ({"backend": "cuda"}, r"backend='cuda'"),
])
def test_ball_map_options_are_checked(options, match):
    V, T = cube_grid(2)
    with pytest.raises(ParameterError, match=match):
        mp.ball_volume_preserving_map(V, T, **options)


def test_app_options_are_checked():
    V, T = cube_grid(1)  # 6 tets
    with pytest.raises(ParameterError, match=r"parts=7: expected at most the solid's 6 tets"):
        mp.equal_volume_partition(V, T, V, parts=7, scheme="slabs")
    with pytest.raises(ParameterError, match=rf"parts=2000: expected an integer in \[1, {MAX_PARTS}\]"):
        mp.equal_volume_partition(V, T, V, parts=2000, scheme="slabs")
    with pytest.raises(ParameterError, match="8 for scheme 'octants'"):
        mp.equal_volume_partition(V, T, V, parts=3)
    with pytest.raises(ParameterError, match=r"capacity=1.5"):
        mp.hollow_shell(V, T, V, capacity=1.5)
    with pytest.raises(ParameterError, match="not both"):
        mp.hollow_shell(V, T, V, capacity=0.5, thickness=0.1)
    with pytest.raises(ParameterError, match=r"tolerance=-1"):
        mp.apps.inverse_map(V, T, V, V, tolerance=-1)


def test_flags_are_named_as_on_the_command_line():
    with pytest.raises(ParameterError, match=r"^--max-faces=2: expected an integer in \[4, 1000000\]"):
        check_options("tetrahedralize", {"max_faces": 2}, flags=True)


def test_filters_declare_the_api_ranges():
    from meshparam.filters.registry import get_filter

    shared = {
        "generate_spherical_conformal_parametrization": "spherical_conformal_map",
        "generate_spherical_area_preserving_parametrization": "spherical_area_preserving_map",
        "generate_ball_volume_preserving_parametrization": "ball_volume_preserving_map",
        "generate_splitting_by_equal_volume": "equal_volume_partition",
    }
    checked = 0
    for filter_name, function in shared.items():
        for name, param in get_filter(filter_name).parameters.items():
            option = SPECS[function].get(name)
            if option is None:
                continue
            if option.range is not None:
                assert param.range == option_range(function, name), (filter_name, name)
            if option.kind == "choice" and param.kind == "choice":
                assert set(param.choices) <= set(option.choices), (filter_name, name)
            checked += 1
    assert checked >= 20


def test_every_count_has_an_upper_bound():
    for function, options in SPECS.items():
        for name, option in options.items():
            if option.kind == "int":
                assert option.range is not None and option.range.maximum is not None, (function, name)


def _cube_file(tmp_path, n=1):
    V, T = cube_grid(n)
    path = tmp_path / "cube.mesh"
    write_tet_mesh(path, V, T)
    return path


@pytest.mark.parametrize("argv, match", [
    (["--scheme", "slabs", "--parts", "1000000000"], rf"--parts=1000000000: expected an integer in \[1, {MAX_PARTS}\]"),
    (["--scheme", "slabs", "--parts", "7"], r"--parts=7: expected at most the solid's 6 tets"),
    (["--scheme", "sectors", "--parts", "-2"], r"--parts=-2"),
])
def test_partition_parts_bounded_before_work(tmp_path, capsys, argv, match):
    src = _cube_file(tmp_path)
    t = time.perf_counter()
    assert main(["partition", str(src), str(tmp_path / "out"), "-q", "--no-picture"] + argv) == 2
    assert time.perf_counter() - t < 5
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.search(match, err), err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, match", [
    (["--edge-length-fraction", "0.001"], r"--edge-length-fraction=0.001: expected a finite number in \[0.005, 1\]"),
    (["--max-faces", "-4"], r"--max-faces=-4"),
    (["--epsilon", "nan"], r"--epsilon=nan"),
])
def test_tetrahedralize_options_bounded(tmp_path, capsys, argv, match):
    from meshparam.surface.io import write_surface

    src = tmp_path / "t.off"
    write_surface(src, TETRA_V, TETRA_F)
    assert main(["tetrahedralize", str(src), str(tmp_path / "o.mesh"), "-q"] + argv) == 2
    assert re.search(match, capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.off"]


def test_a_filter_parameter_violation_is_a_parameter_error():
    from meshparam.filters.errors import FilterParameterError
    from meshparam.filters.registry import get_filter

    spec = get_filter("generate_splitting_by_equal_volume")
    with pytest.raises(ParameterError, match=r"'parts': 2000 is out of range \[1, 1000\]") as info:
        spec.bind({"parts": 2000})
    assert isinstance(info.value, FilterParameterError) and info.value.exit_code == 2
