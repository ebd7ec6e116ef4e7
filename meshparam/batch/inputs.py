"""A batch's inputs: files, folders, globs and manifests, each with its path relative to its root."""
from __future__ import annotations

import csv
import glob
import hashlib
import io
import math
import os
from pathlib import Path, PurePosixPath

from .errors import BatchUsageError

#: Extensions of a manifest: one path a line (``.txt``, ``.lst``) or a CSV with a ``path`` column.
MANIFEST_FORMATS = (".txt", ".lst", ".csv")


def inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _walk(folder: Path, extensions, skip: Path | None):
    """Files under ``folder`` with one of ``extensions`` (hidden files and ``skip`` left out), sorted."""
    found = []
    for root, dirs, files in os.walk(folder):
        rootp = Path(root)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and not (skip and inside(rootp / d, skip)))
        found += [rootp / f for f in sorted(files) if not f.startswith(".") and Path(f).suffix.lower() in extensions]
    return found


def _manifest_entries(path: Path) -> list[tuple[str, int]]:
    """(path as written, line number) of a manifest: one path a line, or a CSV's ``path`` column."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchUsageError(f"manifest {str(path)!r}: unreadable ({exc})") from None
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames or "path" not in [f.strip() for f in reader.fieldnames]:
            raise BatchUsageError(f"manifest {str(path)!r}: no 'path' column (columns: {reader.fieldnames})")
        key = [f for f in reader.fieldnames if f.strip() == "path"][0]
        return [((row.get(key) or "").strip(), i + 2) for i, row in enumerate(reader) if (row.get(key) or "").strip()]
    return [(ln.strip(), i + 1) for i, ln in enumerate(text.splitlines())
            if ln.strip() and not ln.strip().startswith("#")]


def _safe_relative(text: str) -> PurePosixPath | None:
    p = PurePosixPath(text.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or not p.parts:
        return None
    return p


def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    lead = []
    for part in parts:
        if glob.has_magic(part):
            break
        lead.append(part)
    return Path(*lead) if lead else Path(".")


def collect_inputs(inputs, extensions, *, skip: Path | None = None) -> list[tuple[Path, PurePosixPath]]:
    """Every mesh named by ``inputs``: (path, path relative to its root) pairs, in the order given.

    An input is a file, a folder (searched recursively for ``extensions``), a glob (``**`` allowed), or
    a manifest (:data:`MANIFEST_FORMATS`; relative entries are relative to the manifest's folder). A
    folder's or a glob's files keep their path below it; a file or a manifest entry its name (or the
    entry's relative path). ``skip`` (OUTDIR) is never searched. :class:`BatchUsageError` for an input
    that names nothing, a manifest entry that does not exist, or two meshes that would share an output.
    """
    found: list[tuple[Path, PurePosixPath]] = []
    for arg in inputs:
        arg = str(arg)
        path = Path(arg)
        if path.is_dir():
            files = _walk(path, extensions, skip)
            if not files:
                raise BatchUsageError(f"IN {arg!r}: a folder with no {', '.join(extensions)} file")
            found += [(f, PurePosixPath(f.relative_to(path).as_posix())) for f in files]
        elif path.is_file() and path.suffix.lower() in MANIFEST_FORMATS:
            for entry, line in _manifest_entries(path):
                p = Path(entry) if Path(entry).is_absolute() else path.parent / entry
                if not p.is_file():
                    raise BatchUsageError(f"manifest {arg!r} line {line}: {entry!r} is not a file")
                found.append((p, _safe_relative(entry) or PurePosixPath(p.name)))
        elif path.is_file():
            if path.suffix.lower() not in extensions:
                raise BatchUsageError(f"IN {arg!r}: extension {path.suffix!r} is not one of {', '.join(extensions)}")
            found.append((path, PurePosixPath(path.name)))
        elif glob.has_magic(arg):
            root = _glob_root(arg)
            files = []
            for match in sorted(glob.glob(arg, recursive=True)):
                m = Path(match)
                if skip is not None and inside(m, skip):
                    continue
                if m.is_dir():
                    files += _walk(m, extensions, skip)
                elif m.suffix.lower() in extensions and not m.name.startswith("."):
                    files.append(m)
            if not files:
                raise BatchUsageError(f"IN {arg!r}: the pattern matches no {', '.join(extensions)} file")
            found += [(f, PurePosixPath(f.relative_to(root).as_posix())) for f in files]
        else:
            raise BatchUsageError(f"IN {arg!r}: no such file, folder or matching pattern")
    unique, seen = [], set()
    for p, rel in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((p, rel))
    return unique


def parse_size(text) -> int:
    """Bytes of a size such as ``2GB``, ``500MB``, ``1.5GiB`` or ``1000000`` (bytes)."""
    if isinstance(text, (int, float)):
        return int(text)
    s = str(text).strip().upper().replace(" ", "")
    units = {"KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40, "KB": 10**3, "MB": 10**6, "GB": 10**9,
             "TB": 10**12, "K": 2**10, "M": 2**20, "G": 2**30, "B": 1}
    for unit, factor in units.items():
        if s.endswith(unit):
            number = s[: -len(unit)]
            break
    else:
        number, factor = s, 1
    try:
        value = float(number)
    except ValueError:
        raise BatchUsageError(f"--memory-limit {text!r}: not a size (e.g. 2GB, 500MB)") from None
    if not value > 0 or not math.isfinite(value * factor):
        raise BatchUsageError(f"--memory-limit {text!r}: must be a positive, finite size")
    return int(value * factor)

def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
