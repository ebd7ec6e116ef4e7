"""Atomic output files: written under a hidden temporary name in the target's folder, renamed into place.

An output is never half-written and never appears before it is complete; on failure the
temporary file is removed and the target is untouched. The temporary name keeps the target's
extension (writers such as meshio and matplotlib choose the format by it).
"""
from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path


def temporary_path(target) -> Path:
    """A fresh hidden path beside ``target``: ``.<stem>.<random>.tmp<suffix>``."""
    target = Path(target)
    return target.parent / f".{target.stem}.{secrets.token_hex(6)}.tmp{target.suffix}"


def writable_folder_error(folder) -> str | None:
    """Why no file can be created in ``folder`` (or its nearest existing ancestor, where it is missing), or None.

    Creates and removes a hidden probe file: permission bits alone do not tell (root, read-only mounts,
    ``/proc``).
    """
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        return f"{str(folder)!r} is not a folder"
    probe = folder / f".meshparam-probe.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError as exc:
        return f"cannot create files in {str(folder)!r}: {exc.strerror or exc}"
    os.close(fd)
    _discard(probe)
    return None


def _discard(tmp: Path) -> None:
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


@contextmanager
def atomic_path(target):
    """Yield a temporary path to write; on success it is synced and renamed to ``target``.

    Examples
    --------
    >>> with atomic_path("out.txt") as tmp:          # doctest: +SKIP
    ...     tmp.write_text("done")
    """
    target = Path(target)
    tmp = temporary_path(target)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) == str(tmp):
            exc.filename = str(target)  # name the file asked for, not its temporary name
        _discard(tmp)
        raise


def write_atomic(target, write) -> None:
    """Call ``write(fh)`` on a new binary file and move it to ``target`` atomically."""
    with atomic_path(target) as tmp:
        with open(tmp, "xb") as fh:
            write(fh)


class StagedOutputs:
    """Several outputs renamed into place together by :meth:`commit` (a ``with`` block commits).

    On an exception inside the ``with`` block every temporary file is removed and no target is
    touched.
    """

    def __init__(self):
        self._staged: list[tuple[Path, Path]] = []

    def path_for(self, target: Path) -> Path:
        """A fresh temporary path in ``target``'s folder, to be renamed to ``target`` on commit."""
        tmp = temporary_path(target)
        self._staged.append((tmp, Path(target)))
        return tmp

    def commit(self) -> None:
        """Rename every staged file into place (each rename is atomic)."""
        for tmp, target in self._staged:
            os.replace(tmp, target)
        self._staged.clear()

    def discard(self) -> None:
        """Remove the temporary files that exist."""
        for tmp, _ in self._staged:
            _discard(tmp)
        self._staged.clear()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            if isinstance(exc, OSError) and exc.filename is not None:  # name the target, not its temporary file
                targets = {str(tmp): str(target) for tmp, target in self._staged}
                exc.filename = targets.get(str(exc.filename), exc.filename)
            self.discard()
        else:
            self.commit()
        return False
