"""Progress of the long stages: tqdm bars on a terminal, one line per stage otherwise, silent by default.

The library marks its stages (``with stage("L-BFGS", total=400): ... advance()``); nothing is shown
unless a caller asked for it with :func:`reporting` (the ``meshparam`` command does, unless ``-q``).
Inside :func:`reporting` each stage is a tqdm bar with its count, rate and, where the stage knows its
most iterations, an ETA (``bars=True``), or one line when it ends: name, count, seconds (``bars=False``,
for logs and pipes). Outside, :func:`stage` and :func:`advance` cost a context-variable lookup.
"""
from __future__ import annotations

import contextlib
import contextvars
import sys
import time

__all__ = ["reporting", "stage", "advance", "done"]

_REPORTER = contextvars.ContextVar("meshparam_progress", default=None)


class _Stage:
    def __init__(self, reporter, name: str, total, unit: str, depth: int):
        self.reporter, self.name, self.total, self.unit, self.depth = reporter, name, total, unit, depth
        self.count = 0
        self.t0 = time.perf_counter()
        self.bar = None
        if reporter.bars:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=f"{'  ' * depth}{name}", unit=unit, file=reporter.stream,
                            leave=depth == 0, position=depth, dynamic_ncols=True, mininterval=0.2)

    def advance(self, n: int = 1) -> None:
        self.count += n
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        seconds = time.perf_counter() - self.t0
        if self.bar is not None:
            if self.total is not None and self.count < self.total:  # stopped on its progress: show it done
                self.bar.total = self.count
                self.bar.refresh()
            self.bar.close()
            return
        unit = self.unit if self.unit == "it" or self.count == 1 else self.unit + "s"
        count = f": {self.count} {unit}" if self.count else ""
        print(f"{self.reporter.indent}{'  ' * self.depth}{self.name}{count}, {seconds:.2f} s",
              file=self.reporter.stream, flush=True)


class _Reporter:
    def __init__(self, stream, bars: bool, indent: str):
        self.stream, self.bars, self.indent = stream, bars, indent
        self.open: list[_Stage] = []


@contextlib.contextmanager
def reporting(stream=None, *, bars: bool | None = None, indent: str = "  "):
    """Show the stages run inside the block on ``stream`` (default stderr).

    Parameters
    ----------
    stream : file, optional
    bars : bool, optional
        tqdm bars (default: when ``stream`` is a terminal), else one line per stage when it ends.
    indent : str
        Prefix of the one-line form.
    """
    stream = sys.stderr if stream is None else stream
    if bars is None:
        bars = bool(getattr(stream, "isatty", lambda: False)())
    token = _REPORTER.set(_Reporter(stream, bars, indent))
    try:
        yield
    finally:
        _REPORTER.reset(token)


@contextlib.contextmanager
def stage(name: str, total: int | None = None, unit: str = "it"):
    """One stage of the work (nested stages are indented); ``total``: its most steps, for an ETA."""
    reporter = _REPORTER.get()
    if reporter is None:
        yield None
        return
    s = _Stage(reporter, name, total, unit, len(reporter.open))
    reporter.open.append(s)
    try:
        yield s
    finally:
        reporter.open.remove(s)
        s.close()


def done(name: str, seconds: float, detail: str = "") -> float:
    """Report a stage that just ended (timed by the caller) as one line; returns ``seconds``."""
    reporter = _REPORTER.get()
    if reporter is not None:
        text = f"{reporter.indent}{'  ' * len(reporter.open)}{name}{': ' + detail if detail else ''}, {seconds:.2f} s"
        if reporter.bars:
            from tqdm import tqdm

            tqdm.write(text, file=reporter.stream)
        else:
            print(text, file=reporter.stream, flush=True)
    return seconds


def advance(n: int = 1) -> None:
    """One more step of the innermost open stage (nothing when no stage is shown)."""
    reporter = _REPORTER.get()
    if reporter is not None and reporter.open:
        reporter.open[-1].advance(n)
