"""Pipelines: JSON or TOML files listing native pymeshlab filters and ours, run on one input.

``.mlx`` filter scripts hold only native filters (DESIGN.md section 3), so a pipeline is our own file::

    {
      "name": "repair_then_sphere_map",
      "description": "what it is for",
      "steps": [
        {"filter": "meshing_remove_duplicate_vertices", "native": true},
        {"filter": "meshing_merge_close_vertices", "native": true, "params": {"threshold": "0.01%"}},
        {"filter": "meshing_repair_for_parametrization", "params": {"max_hole_size": 100},
         "save": "repaired.obj"},
        {"filter": "generate_spherical_conformal_parametrization"}
      ],
      "output": {"mesh": "sphere.obj", "tet_mesh": "ball.mesh"}
    }

or the same in TOML (``[[steps]]`` tables with ``filter``, ``native``, ``params``, ``save``).

- A step is native when ``"native": true``: it runs with ``MeshSet.apply_filter(filter, **params)``;
  in its parameters ``"5%"`` is a ``pymeshlab.PercentageValue`` and ``{"absolute": x}`` a
  ``pymeshlab.PureValue``. Otherwise it is one of ours (:mod:`meshparam.filters.registry`), its
  parameters read with their declared types (lengths as ``"5%"`` or an absolute number).
- ``save`` (optional) writes the current mesh after the step: a file name, or
  ``{"mesh": NAME, "tet_mesh": NAME}``; with a plain name, tets (if the layer has any) go beside it as
  ``<stem>.mesh``. ``{"new_layers": "part_{index}.obj"}`` writes instead every layer the step added
  (``index`` counts them from 0), each with its tets beside it (for filters that add several layers,
  such as ``generate_splitting_by_equal_volume``).
- ``output`` (optional) names the final files; by default ``<input stem>_<pipeline name><suffix>``
  (the input's suffix, ``.obj`` for a tet-mesh input) and, when the final layer has tets,
  ``<input stem>_<pipeline name>.mesh``; ``{stem}`` in a name given there is the input's stem. A PLY
  keeps the final layer's vertex and face quality and colour (the shipped pipelines end in PLY).

:func:`run_pipeline` checks the whole file (every filter and parameter name, every value) before it
loads the input, then runs the steps, writing after each one ``step_NN_<filter>.json`` (its report:
parameters, seconds, the current mesh's sizes, the outputs; arrays go to ``step_NN_<filter>_<key>.npy``)
and at the end the outputs and ``pipeline_report.json``. Every file is written to a temporary name and
renamed into place. When a step fails, its report (with the error) and ``pipeline_report.json``
(``"ok": false``) are still written, and the error is raised.
"""
from __future__ import annotations

import difflib
import json
import time
from importlib.resources import files
from pathlib import Path

import numpy as np
import pymeshlab

from meshparam.atomic import write_atomic
from meshparam.errors import MeshParamError

from .errors import FilterParameterError, NativeFilterError, PipelineError, UnknownFilterError
from .registry import apply, get_filter
from .spec import json_value
from .store import TET_EXTENSIONS, layer_ids, load_mesh, save_current_mesh, tet_mesh

__all__ = ["inside", "load_pipeline", "run_pipeline", "shipped_pipelines"]

STEP_KEYS = {"filter", "native", "params", "save", "comment"}
TOP_KEYS = {"name", "description", "steps", "output", "comment"}


def shipped_pipelines() -> dict:
    """``{name: path}`` of the ready pipelines shipped in ``meshparam/filters/pipelines/``."""
    folder = files("meshparam.filters") / "pipelines"
    out = {}
    for entry in folder.iterdir():
        if entry.name.endswith((".json", ".toml")):
            out[entry.name.rsplit(".", 1)[0]] = Path(str(entry))
    return dict(sorted(out.items()))


def load_pipeline(source) -> dict:
    """A pipeline as a dict, from a path (``.json`` or ``.toml``), a shipped pipeline's name, or a dict.

    The result is checked (:func:`check_pipeline`); its ``name`` defaults to the file's stem.

    Raises
    ------
    PipelineError
        Unreadable or malformed file, unknown filter or parameter, a value of the wrong type.
    """
    if isinstance(source, dict):
        data, where = dict(source), "pipeline"
    else:
        path = Path(source)
        if not path.exists() and path.suffix == "" and str(source) in shipped_pipelines():
            path = shipped_pipelines()[str(source)]
        where = path.name
        try:
            raw = path.read_bytes()
        except OSError as exc:
            available = ", ".join(shipped_pipelines())
            raise PipelineError(f"{where}: cannot read the pipeline ({exc.strerror or exc}); shipped pipelines: "
                                f"{available}") from None
        try:
            if path.suffix.lower() == ".toml":
                import tomllib

                data = tomllib.loads(raw.decode("utf-8"))
            else:
                data = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise PipelineError(f"{where}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: "
                                f"{exc}") from None
        except RecursionError:
            raise PipelineError(f"{where}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}: "
                                "nested too deeply") from None
        if isinstance(data, dict):
            data.setdefault("name", path.stem)
    check_pipeline(data, where=where)
    return data


def check_pipeline(data, *, where: str = "pipeline") -> list[dict]:
    """Check a pipeline dict before running anything; return its steps with parameters converted
    (``[{"filter", "native", "params", "save"}]``).

    Raises
    ------
    PipelineError
        Naming ``where``, the step (1-based) and the problem.
    """
    if not isinstance(data, dict):
        raise PipelineError(f"{where}: a pipeline is an object with a 'steps' list, got {type(data).__name__}")
    extra = set(data) - TOP_KEYS
    if extra:
        raise PipelineError(f"{where}: unknown key(s) {', '.join(sorted(extra))}; allowed: {', '.join(sorted(TOP_KEYS))}")
    if "name" in data:
        _plain_name(f"{where}: name", data["name"])  # part of the default output names
    steps = data.get("steps")
    if not isinstance(steps, list) or not steps:
        raise PipelineError(f"{where}: 'steps' must be a non-empty list")
    out = []
    for i, step in enumerate(steps, 1):
        at = f"{where}: step {i}"
        if not isinstance(step, dict) or not isinstance(step.get("filter"), str):
            raise PipelineError(f"{at}: a step is an object with a 'filter' name")
        extra = set(step) - STEP_KEYS
        if extra:
            raise PipelineError(f"{at} ({step['filter']}): unknown key(s) {', '.join(sorted(extra))}; allowed: "
                                f"{', '.join(sorted(STEP_KEYS))}")
        native = step.get("native", False)
        if not isinstance(native, bool):
            raise PipelineError(f"{at} ({step['filter']}): 'native' must be true or false")
        params = step.get("params", {})
        if not isinstance(params, dict):
            raise PipelineError(f"{at} ({step['filter']}): 'params' must be an object")
        name = step["filter"]
        converted = _native_params(at, name, params) if native else _our_params(at, name, params)
        save = _check_save(at, name, step.get("save"))
        out.append({"filter": name, "native": native, "params": converted, "save": save})
    output = data.get("output")
    if output is not None:
        if not isinstance(output, dict) or set(output) - {"mesh", "tet_mesh"}:
            raise PipelineError(f"{where}: 'output' must be an object with 'mesh' and/or 'tet_mesh' file names")
        for key, value in output.items():
            _plain_name(f"{where}: output {key}", value)
    _check_schema(data, where)
    return out


def pipeline_schema() -> dict:
    """The JSON Schema of pipeline files (``meshparam/filters/pipeline.schema.json``, shipped in the package;
    editors validate pipeline files with it). :func:`check_pipeline` checks a pipeline against it after its
    own checks, whose messages name the step and the filter."""
    return json.loads((files("meshparam.filters") / "pipeline.schema.json").read_text(encoding="utf-8"))


def _check_schema(data, where: str) -> None:
    try:
        import jsonschema
    except ImportError:  # pragma: no cover - a dependency; the checks above hold without it
        return
    errors = sorted(jsonschema.Draft202012Validator(pipeline_schema()).iter_errors(data), key=lambda e: list(e.path))
    if errors:
        err = errors[0]
        at = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise PipelineError(f"{where}: {at}: {err.message} (pipeline.schema.json)")


def _our_params(at, name, params) -> dict:
    try:
        spec = get_filter(name)
    except UnknownFilterError as err:
        raise PipelineError(f"{at}: {err}") from None
    converted = {}
    try:
        spec.bind({key: None for key in params if key not in spec.parameters})  # unknown names
        for key, value in params.items():
            converted[key] = spec.parameters[key].from_json(name, value)
    except FilterParameterError as err:
        raise PipelineError(f"{at}: {err}") from None
    return converted


_PROBE = None


def _native_parameter_names(name):
    """Parameter names of a native filter (from its defaults on a probe cube), or None if unknown."""
    global _PROBE
    if _PROBE is None:
        _PROBE = pymeshlab.MeshSet()
        _PROBE.create_cube()
    try:
        return set(_PROBE.filter_parameter_values(name))
    except pymeshlab.PyMeshLabException:
        return None


def _native_params(at, name, params) -> dict:
    natives = pymeshlab.filter_list()
    if name not in natives:
        close = difflib.get_close_matches(name, natives, n=5, cutoff=0.5)
        hint = f"; closest native filters: {', '.join(close)}" if close else ""
        try:
            get_filter(name)
            hint += f"; {name} is a meshparam filter: drop \"native\": true"
        except UnknownFilterError:
            pass
        raise PipelineError(f"{at}: {name!r} is not a native pymeshlab filter{hint}")
    known = _native_parameter_names(name)
    converted = {}
    for key, value in params.items():
        if known is not None and key not in known:
            raise PipelineError(f"{at}: native {name}: no parameter {key!r}; its parameters: "
                                f"{', '.join(sorted(known)) or 'none'}")
        converted[key] = _native_value(at, name, key, value)
    return converted


def _native_value(at, name, key, value):
    if isinstance(value, str) and value.strip().endswith("%"):
        try:
            return pymeshlab.PercentageValue(float(value.strip()[:-1]))
        except (ValueError, pymeshlab.InvalidPercentageException):
            raise PipelineError(f"{at}: native {name}: parameter {key!r}: not a percentage in [0, 100]: "
                                f"{value!r}") from None
    if isinstance(value, dict):
        if set(value) == {"absolute"} and isinstance(value["absolute"], (int, float)):
            return pymeshlab.PureValue(float(value["absolute"]))
        raise PipelineError(f"{at}: native {name}: parameter {key!r}: an object value must be "
                            "{\"absolute\": number}")
    return value


def _plain_name(at, value) -> str:
    if not isinstance(value, str) or not _is_plain(value):
        shown = repr(value) if isinstance(value, (str, int, float, bool)) or value is None else type(value).__name__
        raise PipelineError(f"{at}: {shown} must be a plain file name (written into the output folder)")
    return value


def _is_plain(name: str) -> bool:
    """A file name without a folder part: no separator (of either platform), not '.', '..' or empty, no NUL."""
    return bool(name) and name not in (".", "..") and not set(name) & {"/", "\\", "\0"} and Path(name).name == name


def inside(outdir: Path, name: str) -> Path:
    """``outdir / name``, or a PipelineError unless that is a file directly inside ``outdir`` once every
    symbolic link is resolved (a link at ``name`` that leads out of the folder is refused)."""
    outdir = Path(outdir)
    if not _is_plain(name):
        raise PipelineError(f"{name!r} is not a plain file name: refusing to write outside the output folder "
                            f"{str(outdir)!r}")
    target = outdir / name
    root = outdir.resolve()
    if target.resolve().parent != root:
        raise PipelineError(f"{name!r} would be written outside the output folder {str(outdir)!r} (it resolves to "
                            f"{str(target.resolve())!r})")
    return target


def _check_save(at, name, save):
    if save is None:
        return None
    if isinstance(save, str):
        _plain_name(f"{at} ({name}): save", save)
        return {"mesh": save, "tet_mesh": None, "tets_beside": True}
    if isinstance(save, dict) and set(save) == {"new_layers"}:
        pattern = save["new_layers"]
        if not isinstance(pattern, str) or "{index}" not in pattern:
            raise PipelineError(f"{at} ({name}): save new_layers must be a file name with '{{index}}' in it, "
                                f"got {pattern!r}")
        _plain_name(f"{at} ({name}): save new_layers", pattern.replace("{index}", "0"))
        return {"mesh": None, "tet_mesh": None, "tets_beside": True, "new_layers": pattern}
    if isinstance(save, dict) and save and not set(save) - {"mesh", "tet_mesh"}:
        for key, value in save.items():
            _plain_name(f"{at} ({name}): save {key}", value)
        return {"mesh": save.get("mesh"), "tet_mesh": save.get("tet_mesh"), "tets_beside": False}
    raise PipelineError(f"{at} ({name}): 'save' must be a file name or an object with 'mesh'/'tet_mesh' names")


# --------------------------------------------------------------------------------------------------
def write_json(path: Path, data) -> None:
    """``data`` as indented JSON at ``path``, atomically."""
    text = json.dumps(data, indent=2, default=_json_default) + "\n"
    write_atomic(Path(path), lambda fh: fh.write(text.encode("utf-8")))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (pymeshlab.PercentageValue, pymeshlab.PureValue)):
        return json_value(value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, tuple)):
        return list(value)
    return repr(value)


def _jsonable(outputs: dict, outdir: Path, prefix: str) -> dict:
    """``outputs`` with every array written to ``<prefix>_<key>.npy`` and replaced by a reference."""
    out = {}
    for key, value in outputs.items():
        if isinstance(value, np.ndarray):
            path = inside(outdir, f"{prefix}_{key}.npy")
            write_atomic(path, lambda fh, v=value: np.save(fh, v))
            out[key] = {"array": path.name, "shape": list(value.shape), "dtype": str(value.dtype)}
        elif isinstance(value, dict):
            out[key] = _jsonable(value, outdir, f"{prefix}_{key}")
        else:
            out[key] = value
    return out


def _mesh_summary(ms) -> dict:
    if ms.mesh_number() == 0:
        return {}
    mesh = ms.current_mesh()
    tets = tet_mesh(ms)
    return {"id": ms.current_mesh_id(), "label": mesh.label(), "vertices": mesh.vertex_number(),
            "faces": mesh.face_number(), "tets": None if tets is None else len(tets[1])}


def _save_new_layers(ms, outdir: Path, pattern: str, before: list[int]) -> list[dict]:
    """Write every layer not in ``before`` as ``pattern`` (``{index}`` from 0), tets beside; keep the current one."""
    current = ms.current_mesh_id()
    written = []
    for index, layer in enumerate(i for i in layer_ids(ms) if i not in set(before)):
        ms.set_current_mesh(layer)
        written.append(_save(ms, outdir, pattern.replace("{index}", str(index)), None, tets_beside=True))
    ms.set_current_mesh(current)
    return written


def _save(ms, outdir: Path, mesh_name: str | None, tet_name: str | None, *, tets_beside: bool) -> dict:
    """Write the current mesh as ``mesh_name`` and its tets (if any) as ``tet_name`` (or, with
    ``tets_beside``, as ``<mesh stem>.mesh``); either name may be None."""
    if tets_beside and mesh_name is not None:
        tet_name = Path(mesh_name).stem + ".mesh"
    if mesh_name is not None:
        return save_current_mesh(ms, inside(outdir, mesh_name),
                                 tet_path=None if tet_name is None else inside(outdir, tet_name))
    written = {"mesh": None, "tet_mesh": None}
    tets = tet_mesh(ms)
    if tets is not None and tet_name is not None:
        from meshparam.solid.io import write_tet_mesh

        write_tet_mesh(inside(outdir, tet_name), tets[0], tets[1])
        written["tet_mesh"] = str(outdir / tet_name)
    return written


def run_pipeline(pipeline, input_path, outdir, *, progress=None, overrides: dict | None = None) -> list[dict]:
    """Run a pipeline on one input file and write its outputs and reports into ``outdir``.

    Parameters
    ----------
    pipeline : str, os.PathLike or dict
        A ``.json``/``.toml`` file, the name of a shipped pipeline (:func:`shipped_pipelines`), or the
        pipeline itself as a dict (see the module docstring for the format).
    input_path : str or os.PathLike
        A surface (anything pymeshlab loads) or a tet mesh (``.mesh``, ``.msh``, ``.vtu``, ``.vtk``).
    outdir : str or os.PathLike
        Output folder, created if missing.
    progress : callable, optional
        Called with one line of text per step start and end.
    overrides : dict, optional
        ``{"filter_name.parameter": value}``: parameter values that replace (or add to) those of every
        step running that filter, given as in a pipeline file (e.g. ``"20%"``).

    Returns
    -------
    list of dict
        One report per step (as written to ``step_NN_<filter>.json``): ``step``, ``filter``, ``native``,
        ``params``, ``seconds``, ``mesh`` (the current mesh after the step: id, label, sizes, tets),
        ``outputs`` and ``saved``.

    Raises
    ------
    PipelineError
        The pipeline cannot run (checked before the input is read).
    MeshParamError
        A step failed (its report, with the error, is written first); e.g.
        :class:`~meshparam.filters.errors.UnrepairableMeshError`,
        :class:`~meshparam.filters.errors.FilterPreconditionError`, :class:`NativeFilterError`.
    """
    say = progress or (lambda _msg: None)
    data = load_pipeline(pipeline)
    if overrides:
        data = _with_overrides(data, overrides)
    steps = check_pipeline(data, where=str(data.get("name", "pipeline")))
    name = str(data.get("name", "pipeline"))
    src = Path(input_path)
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    output = data.get("output") or {}
    stem = f"{src.stem}_{name}"
    # '{stem}' in an output name is the input's file name without its extension
    mesh_name = (output.get("mesh") or stem + (".obj" if src.suffix.lower() in TET_EXTENSIONS else src.suffix)
                 ).replace("{stem}", src.stem)
    tet_name = (output.get("tet_mesh") or stem + ".mesh").replace("{stem}", src.stem)
    for key, value in (("mesh", mesh_name), ("tet_mesh", tet_name)):
        _plain_name(f"{name}: output {key}", value)
    saved = [s["save"][k] for s in steps if s["save"] for k in ("mesh", "tet_mesh") if s["save"].get(k)]
    reports = [f"step_{i:02d}_{s['filter']}.json" for i, s in enumerate(steps, 1)] + ["pipeline_report.json"]
    for target in [mesh_name, tet_name] + saved + reports:
        if inside(outdir, target).resolve() == src.resolve():
            raise PipelineError(f"{name}: output {target!r} would overwrite the input {str(src)!r}")

    ms = pymeshlab.MeshSet()
    t = time.perf_counter()
    load_mesh(ms, src)
    say(f"{name}: read {src} ({_mesh_summary(ms)['vertices']} vertices) in {time.perf_counter() - t:.2f} s")
    reports = []
    summary = {"pipeline": name, "description": data.get("description", ""), "input": str(src),
               "outdir": str(outdir), "steps": reports, "outputs": None, "ok": False}
    n = len(steps)
    for i, step in enumerate(steps, 1):
        prefix = f"step_{i:02d}_{step['filter']}"
        kind = "native" if step["native"] else "meshparam"
        say(f"step {i}/{n}: {step['filter']} ({kind}) ...")
        report = {"step": i, "filter": step["filter"], "native": step["native"],
                  "params": {k: json_value(v) for k, v in step["params"].items()}}
        t = time.perf_counter()
        layers_before = layer_ids(ms) if step["save"] and step["save"].get("new_layers") else None
        try:
            if step["native"]:
                try:
                    result = ms.apply_filter(step["filter"], **step["params"]) or {}
                except pymeshlab.PyMeshLabException as exc:
                    raise NativeFilterError(f"{name}: step {i} (native {step['filter']}): pymeshlab: "
                                            f"{str(exc).strip()}") from None
                outputs = dict(result)
            else:
                outputs = apply(ms, step["filter"], **step["params"])
                outputs.pop("filter", None)
                report["params"] = outputs.pop("params")
            report["seconds"] = round(time.perf_counter() - t, 4)
            report["mesh"] = _mesh_summary(ms)
            report["outputs"] = _jsonable(outputs, outdir, prefix)
            if step["save"] and step["save"].get("new_layers"):
                report["saved"] = _save_new_layers(ms, outdir, step["save"]["new_layers"], layers_before)
            else:
                report["saved"] = (_save(ms, outdir, step["save"]["mesh"], step["save"]["tet_mesh"],
                                         tets_beside=step["save"]["tets_beside"]) if step["save"] else None)
        except (MeshParamError, OSError) as exc:
            report["seconds"] = round(time.perf_counter() - t, 4)
            report["error"] = {"type": type(exc).__name__, "message": str(exc),
                               "exit_code": getattr(exc, "exit_code", 1)}
            reports.append(report)
            write_json(inside(outdir, f"{prefix}.json"), report)
            write_json(inside(outdir, "pipeline_report.json"), summary)
            say(f"step {i}/{n}: {step['filter']} failed: {exc}")
            raise
        reports.append(report)
        write_json(inside(outdir, f"{prefix}.json"), report)
        say(f"step {i}/{n}: {step['filter']} done in {report['seconds']:.2f} s")
    has_tets = tet_mesh(ms) is not None
    summary["outputs"] = _save(ms, outdir, mesh_name, tet_name if has_tets else None, tets_beside=False)
    summary["ok"] = True
    write_json(inside(outdir, "pipeline_report.json"), summary)
    say(f"{name}: wrote {summary['outputs']['mesh']}"
        + (f" and {summary['outputs']['tet_mesh']}" if summary["outputs"]["tet_mesh"] else ""))
    return reports


def _with_overrides(data: dict, overrides: dict) -> dict:
    data = json.loads(json.dumps(data, default=_json_default))  # a deep copy of plain data
    used = set()
    for step in data.get("steps", []):
        if not isinstance(step, dict):
            continue
        for key, value in overrides.items():
            fname, _, pname = key.rpartition(".")
            if not fname or not pname:
                raise PipelineError(f"override {key!r}: expected FILTER.PARAMETER")
            if step.get("filter") == fname:
                step.setdefault("params", {})[pname] = value
                used.add(key)
    unused = set(overrides) - used
    if unused:
        raise PipelineError(f"override {', '.join(sorted(unused))}: no step of the pipeline runs that filter")
    return data
