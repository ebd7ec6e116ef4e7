"""A batch's job: the ``meshparam`` subcommand or pipeline run on each mesh, its options and its outputs' names."""
from __future__ import annotations

import contextlib
import io
import shlex
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from ..solid.io import TET_FORMATS
from ..surface.io import SURFACE_FORMATS
from .errors import BatchUsageError
from .inputs import file_sha256

#: The jobs besides a pipeline file, and the input extensions each takes.
JOBS = {
    "sphere": SURFACE_FORMATS,
    "ball": TET_FORMATS + SURFACE_FORMATS,
    "partition": TET_FORMATS + SURFACE_FORMATS,
    "hollow": TET_FORMATS + SURFACE_FORMATS,
}
#: Job options that name files: the batch names every output itself, inside OUTDIR.
PATH_OPTIONS = {"report": "--report", "picture": "--picture", "histogram": "--histogram",
                "cavity": "--cavity", "shell_tets": "--shell-tets", "map": "--map"}


@dataclass(frozen=True)
class Job:
    """One job: the ``meshparam`` subcommand, its options, and how outputs are named."""

    name: str  # sphere, ball, partition, hollow, or run (a pipeline)
    options: tuple = ()
    pipeline: str | None = None

    @property
    def extensions(self) -> tuple:
        return JOBS.get(self.name, TET_FORMATS + SURFACE_FORMATS)

    @property
    def folder_output(self) -> bool:
        return self.name in ("partition", "run")

    pipeline_sha256: str | None = None

    def signature(self) -> str:
        """The job as one string: what ``--resume`` compares besides the input's hash (a pipeline by its
        path and its content's sha256)."""
        head = [self.name] + ([self.pipeline] if self.pipeline else [])
        if self.pipeline_sha256:
            head.append(f"sha256:{self.pipeline_sha256}")
        return shlex.join(head + list(self.options))

    def extra_targets(self, rel: PurePosixPath) -> list[PurePosixPath]:
        """Files besides output and report: ``ball`` on a surface writes its solid beside the map."""
        if self.name == "ball" and rel.suffix.lower() in SURFACE_FORMATS:
            out = self.targets(rel)[0]
            return [out.with_name(f"{out.stem}_solid{out.suffix}")]
        return []

    def targets(self, rel: PurePosixPath) -> tuple[PurePosixPath, PurePosixPath]:
        """(output, report) of the input ``rel``, relative to OUTDIR."""
        stem = rel.with_suffix("")
        if self.folder_output:
            return stem, stem / ("pipeline_report.json" if self.name == "run" else "report.json")
        if self.name == "sphere":
            # STL keeps no vertex rows and stores float32: the map goes to PLY (exact, same rows)
            out = rel.with_suffix(".ply") if rel.suffix.lower() == ".stl" else rel
        elif self.name == "ball":
            out = rel.with_suffix(".vtu")
        else:
            out = rel.with_suffix(".stl")
        return out, stem.with_name(stem.name + ".json")

    def argv(self, src: Path, out: Path, report: Path) -> list[str]:
        """The ``meshparam`` arguments that run this job on one mesh."""
        if self.name == "run":
            return ["run", self.pipeline, str(src), str(out), "-q", *self.options]
        argv = [self.name, str(src), str(out), "-q", *self.options]
        if self.name != "partition":  # partition writes OUTDIR/report.json itself
            argv += ["--report", str(report)]
        return argv


def make_job(job: str, options=()) -> Job:
    """The :class:`Job` of ``job`` (a job name, a pipeline file, or a shipped pipeline's name) and its
    command-line ``options``, checked by the job's own parser; :class:`BatchUsageError` otherwise."""
    options = tuple(str(o) for o in options)
    if job in JOBS:
        spec = Job(job, options)
    else:
        from ..filters.pipeline import shipped_pipelines

        path = Path(job)
        if path.suffix.lower() in (".json", ".toml") and path.is_file():
            spec = Job("run", options, str(path.resolve()), file_sha256(path))
        elif job in shipped_pipelines():
            spec = Job("run", options, job, file_sha256(shipped_pipelines()[job]))
        else:
            raise BatchUsageError(f"JOB {job!r}: not one of {', '.join(JOBS)}, a pipeline file (.json, .toml) "
                                  "or a shipped pipeline")
    _check_options(spec)
    return spec


def _check_options(spec: Job) -> None:
    from ..cli import build_parser

    probe = ["in.obj", "out.obj"] if spec.name != "run" else [spec.pipeline, "in.obj", "out"]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            args = build_parser().parse_args([spec.name, *probe, *spec.options])
        except SystemExit:
            lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
            why = lines[-1].split("error:", 1)[1].strip() if lines else "invalid"
            raise BatchUsageError(f"job options {shlex.join(spec.options)!r}: {why}") from None
    for dest, flag in PATH_OPTIONS.items():
        if isinstance(getattr(args, dest, None), str):  # (partition's ``picture`` is a switch)
            raise BatchUsageError(f"job option {flag} names a file: a batch names every output itself "
                                  "(outputs and reports under --out)")


def option_flags(options: dict) -> list[str]:
    """Job options given as keywords (``method="equiareal"``, ``best_angles=True``) as command-line flags."""
    flags = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            if value is False:
                flags.append("--no-" + key.replace("_", "-"))
            continue
        if value is True:
            flags.append(flag)
        elif isinstance(value, (list, tuple)):
            for v in value:
                flags += [flag, str(v)]
        else:
            flags += [flag, str(value)]
    return flags
