"""A batch's summary table: one row per mesh (:data:`CORE_COLUMNS`, then the report's measures), CSV and Parquet."""
from __future__ import annotations

import io
from pathlib import Path

from ..atomic import write_atomic

#: Columns every summary has, in this order (the report's measures follow, sorted).
CORE_COLUMNS = {
    "input": "string", "relative": "string", "output": "string", "report": "string", "sha256": "string",
    "job": "string", "options": "string", "status": "string", "exit_code": "Int64", "error": "string",
    "attempts": "Int64", "n_vertices": "Int64", "n_faces": "Int64", "n_tets": "Int64",
    "seconds": "float64", "map_seconds": "float64", "peak_mb": "float64", "worker": "string",
}
#: Statuses of a row, by the child's exit code (others: timeout, memory_limit, crashed, worker_died).
EXIT_STATUS = {0: "ok", 1: "bug", 2: "usage_error", 3: "rejected", 4: "backend_unavailable", 130: "interrupted"}


def summary_frame(rows):
    """The summary as a pandas DataFrame: :data:`CORE_COLUMNS` (typed), then the measures, sorted."""
    import pandas as pd

    df = pd.DataFrame(list(rows))
    for col in CORE_COLUMNS:
        if col not in df:
            df[col] = None
    extra = sorted(c for c in df.columns if c not in CORE_COLUMNS)
    df = df[list(CORE_COLUMNS) + extra]
    for col, dtype in CORE_COLUMNS.items():
        df[col] = df[col].astype(dtype)
    for col in extra:
        if col != "resumed":
            df[col] = pd.to_numeric(df[col], errors="coerce").astype("float64")
    return df


def write_summary(df, outdir: Path) -> None:
    """``summary.csv`` and ``summary.parquet`` in ``outdir``, each written to a temporary name and renamed."""
    write_atomic(outdir / "summary.csv", lambda fh: fh.write(df.to_csv(index=False).encode("utf-8")))
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    write_atomic(outdir / "summary.parquet", lambda fh: fh.write(buf.getvalue()))


def _finished_rows(outdir: Path) -> dict:
    """``{input path: row}`` of the rows of an earlier summary that finished (status ok)."""
    import pandas as pd

    path = outdir / "summary.parquet"
    try:
        df = pd.read_parquet(path) if path.is_file() else pd.read_csv(outdir / "summary.csv")
    except (OSError, ValueError, ImportError):
        return {}
    done = {}
    for row in df.to_dict("records"):
        if row.get("status") == "ok":
            done[str(row.get("input"))] = {k: v for k, v in row.items() if not _is_missing(v)}
    return done


def _is_missing(value) -> bool:
    try:
        import pandas as pd

        return bool(pd.isna(value))
    except (TypeError, ValueError):
        return False


def exit_code(df) -> int:
    """The batch's exit code: 0 all finished, 1 a mesh met a bug, 4 a mesh's requested backend is missing,
    3 some meshes rejected or failed."""
    status = set(df["status"].astype(str)) if len(df) else set()
    if status & {"bug", "crashed"}:
        return 1
    if "backend_unavailable" in status:
        return 4
    return 0 if status <= {"ok"} else 3
