"""A seeded mutator of mesh files and a runner that checks what ``meshparam`` makes of each mutant (issue 15).

A mutant is a dev mesh with one to three mutations: a line deleted, duplicated or swapped with another,
a number turned NaN, infinite, huge, negative, zero or another vertex index, flipped bytes, a truncation.
Mutant ``i`` of a file is drawn from ``random.Random(f"{seed}:{name}:{i}")``, so its recipe (the list of
mutations, as text) and the mutant itself can be rebuilt from ``(seed, name, i)`` alone.

Each mutant goes through the in-process entry point :func:`meshparam.cli.main` (``sphere`` for a surface,
``ball`` for a tet mesh), and :func:`check` states the contract: exit code 0, 2, 3 or 4; for 0 an output
with the input's rows on the unit sphere (ball: boundary on the sphere, interior inside) without folded
faces or inverted tets; otherwise no output, no temporary file, and one error line naming the file.

Run as a script for a larger campaign: ``python tests/fuzzing.py --mutants 3000``; rebuild one mutant with
``python tests/fuzzing.py ../shared/meshes/knight_1k.off --write 86 /tmp/knight_86.off``.
"""
from __future__ import annotations

import contextlib
import io
import random
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SEED = 15
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")

#: Exit-1 messages whose cause lies in the numerics of meshparam/maps, recorded and excluded from the
#: failures by exactly their category. None now: the conformal map's "folded faces remain" on
#: self-intersecting mutants (knight_1k.off mutant 86, spot.obj mutant 6) ends in a mapped surface or in
#: exit 3 (NotRepresentableError, the measured area ratio) since the repair works region by region.
NUMERICS_EXIT_1: tuple[str, ...] = ()


@dataclass
class Source:
    """A dev mesh to mutate: its bytes split into lines (newline kept)."""

    path: Path
    lines: list = field(repr=False)
    n_vertices: int

    @classmethod
    def load(cls, path) -> "Source":
        path = Path(path)
        data = path.read_bytes()
        lines = data.splitlines(keepends=True)
        if path.suffix == ".obj":
            n = sum(1 for ln in lines if ln.startswith(b"v "))
        else:
            n = max(8, len(lines) // 3)
        return cls(path, lines, n)


def mutate(source: Source, index: int, *, seed: int = SEED) -> tuple[bytes, list[str]]:
    """Mutant ``index`` of ``source`` and its recipe."""
    rng = random.Random(f"{seed}:{source.path.name}:{index}")
    lines = list(source.lines)
    recipe = []
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        op = rng.choice(("delete", "duplicate", "swap", "number", "number", "number", "flip", "truncate"))
        if not lines:
            break
        k = rng.randrange(len(lines))
        if op == "delete":
            recipe.append(f"delete line {k + 1}")
            del lines[k]
        elif op == "duplicate":
            recipe.append(f"duplicate line {k + 1}")
            lines.insert(k, lines[k])
        elif op == "swap":
            j = rng.randrange(len(lines))
            recipe.append(f"swap lines {k + 1} and {j + 1}")
            lines[k], lines[j] = lines[j], lines[k]
        elif op == "number":
            for _ in range(20):  # a line with a number in it
                numbers = list(_NUMBER.finditer(lines[k]))
                if numbers:
                    break
                k = rng.randrange(len(lines))
            if not numbers:
                continue
            m = rng.choice(numbers)
            new = rng.choice((b"nan", b"inf", b"-inf", b"1e308", b"-1e308", b"1" + b"0" * 29, b"0", b"-1",
                              b"-" + m.group().lstrip(b"+-"), str(rng.randrange(source.n_vertices + 2)).encode(),
                              str(rng.randrange(source.n_vertices + 2)).encode(), b"1e-300", b"0.5"))
            recipe.append(f"line {k + 1}: number {m.group().decode()!r} -> {new.decode()!r}")
            lines[k] = lines[k][:m.start()] + new + lines[k][m.end():]
        elif op == "flip":
            data = bytearray(b"".join(lines))
            flips = []
            for _ in range(rng.randint(1, 3)):
                pos = rng.randrange(len(data))
                bit = 1 << rng.randrange(8)
                data[pos] ^= bit
                flips.append(f"{pos}^{bit}")
            recipe.append(f"flip bytes {', '.join(flips)}")
            lines = bytes(data).splitlines(keepends=True)
        else:
            data = b"".join(lines)
            cut = rng.randrange(len(data))
            recipe.append(f"truncate at byte {cut} of {len(data)}")
            lines = data[:cut].splitlines(keepends=True)
    return b"".join(lines), recipe


@dataclass
class Outcome:
    """What one mutant gave: its exit code, stderr, and the contract violations found (empty: fine)."""

    source: str
    seed: int
    index: int
    recipe: list
    code: int
    seconds: float
    error: str
    problems: list

    def describe(self) -> str:
        return (f"{self.source} mutant {self.index} (seed {self.seed}): {'; '.join(self.recipe)} -> exit {self.code}: "
                f"{self.error.strip()} {'; '.join(self.problems)}")


def run_mutant(source: Source, index: int, folder: Path, *, seed: int = SEED, options=(), job=None) -> Outcome:
    """Write mutant ``index`` into ``folder``, run ``meshparam JOB`` (with ``options``) on it, check the result.

    ``job`` is ``sphere`` for a surface and ``ball`` for a tet mesh unless given: ``ball`` on a surface
    tetrahedralizes it first (fTetWild) and writes the solid beside the map.
    """
    from meshparam.cli import main

    data, recipe = mutate(source, index, seed=seed)
    for old in folder.iterdir():
        old.unlink()
    src = folder / f"mutant_{index}{source.path.suffix}"
    src.write_bytes(data)
    outdir = folder / "out"
    outdir.mkdir()
    surface = source.path.suffix.lower() in (".obj", ".off", ".ply", ".stl")
    job = job or ("sphere" if surface else "ball")
    out = outdir / ("sphere.ply" if job == "sphere" else "ball.mesh")
    argv = [job, str(src), str(out), "-q", *options]
    err = io.StringIO()
    t = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    seconds = time.perf_counter() - t
    solid = out.with_name(out.stem + "_solid" + out.suffix) if surface and job == "ball" else None
    problems = check(code, src, out, err.getvalue(), surface=surface and job == "sphere", solid=solid)
    for old in outdir.iterdir():
        old.unlink()
    outdir.rmdir()
    return Outcome(source.path.name, seed, index, recipe, code, seconds, err.getvalue(), problems)


def check(code: int, src: Path, out: Path, err: str, *, surface: bool, solid: Path | None = None) -> list[str]:
    """The contract violations of one run (an empty list when it kept the contract).

    ``solid``: the tetrahedralized surface that ``ball`` writes beside ``out`` for a surface input; the
    map is then checked against it.
    """
    problems = []
    if code not in (0, 2, 3, 4):
        return [f"exit code {code}"]
    left = sorted(p.name for p in out.parent.iterdir() if p != out and not (code == 0 and p == solid))
    if left:
        problems.append(f"left behind: {left}")
    if code != 0:
        if out.exists():
            problems.append("an output was written")
        lines = err.strip().splitlines()
        errors = [ln for ln in lines if ln.startswith("meshparam: error:")]
        others = [ln for ln in lines if not ln.startswith(("meshparam: error:", "meshparam: warning:"))]
        if len(errors) != 1 or others:
            problems.append(f"not one error line: {lines!r}")
        elif src.name not in errors[0]:
            problems.append("the message does not name the file")
        return problems
    if not out.exists():
        return ["exit 0 without an output"]
    try:
        if solid is not None and not solid.exists():
            return ["exit 0 without the tetrahedralized solid"]
        problems += _check_sphere(src, out) if surface else _check_ball(solid or src, out)
    except Exception as exc:  # noqa: BLE001 - a contract failure, reported with its reason
        problems.append(f"the output could not be checked: {type(exc).__name__}: {exc}")
    return problems


def _check_sphere(src: Path, out: Path) -> list[str]:
    from meshparam.surface.bijectivity import folded_faces
    from meshparam.surface.io import read_surface
    from meshparam.surface.validation import validate_surface

    V, F = read_surface(src)
    U, G = read_surface(out)
    problems = []
    if U.shape != V.shape or not np.array_equal(F, G):
        return [f"rows differ: {V.shape} {F.shape} -> {U.shape} {G.shape}"]
    radius = float(np.abs(np.linalg.norm(U, axis=1) - 1).max())
    if not radius <= 1e-9:
        problems.append(f"radius error {radius:.3g}")
    folds = folded_faces(U, F, orientation=validate_surface(V, F).orientation).size
    if folds:
        problems.append(f"{folds} folded faces")
    return problems


def _check_ball(src: Path, out: Path) -> list[str]:
    from meshparam.solid.io import read_tet_mesh
    from meshparam.solid.laplacian import tet_volumes
    from meshparam.solid.validation import validate_tet_mesh

    V, T = read_tet_mesh(src)
    U, S = read_tet_mesh(out)
    if U.shape != V.shape or not np.array_equal(T, S):
        return [f"rows differ: {V.shape} {T.shape} -> {U.shape} {S.shape}"]
    info = validate_tet_mesh(V, T)
    problems = []
    bv = np.unique(info.boundary_faces)
    radius = float(np.abs(np.linalg.norm(U[bv], axis=1) - 1).max())
    if not radius <= 1e-9:
        problems.append(f"boundary radius error {radius:.3g}")
    inner = np.setdiff1d(np.unique(T), bv)
    if inner.size and not np.linalg.norm(U[inner], axis=1).max() < 1:
        problems.append("an interior vertex outside the ball")
    sign = -1.0 if info.flipped_tets else 1.0
    inverted = int((sign * tet_volumes(U, T) <= 0).sum())
    if inverted:
        problems.append(f"{inverted} inverted tets")
    return problems


def campaign(paths, counts, folder: Path, *, seed: int = SEED, options=(), job=None) -> list[Outcome]:
    """Run ``counts[k]`` mutants of ``paths[k]`` each (in ``folder``, emptied as it goes)."""
    folder.mkdir(parents=True, exist_ok=True)
    outcomes = []
    for path, count in zip(paths, counts):
        source = Source.load(path)
        outcomes += [run_mutant(source, i, folder, seed=seed, options=options, job=job) for i in range(count)]
    return outcomes


def failures(outcomes) -> tuple[list[Outcome], list[Outcome]]:
    """(contract failures, exit-1 runs of a known numerics category)."""
    known = [o for o in outcomes
             if o.code == 1 and any(re.search(p, o.error, re.MULTILINE) for p in NUMERICS_EXIT_1)]
    bad = [o for o in outcomes if (o.problems and o not in known)]
    return bad, known


def histogram(outcomes) -> str:
    codes = Counter(o.code for o in outcomes)
    return ", ".join(f"exit {c}: {n}" for c, n in sorted(codes.items()))


if __name__ == "__main__":  # pragma: no cover - the larger campaign by hand
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path)
    parser.add_argument("--mutants", type=int, default=1000, help="mutants per file")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--write", nargs=2, metavar=("INDEX", "OUT"),
                        help="write mutant INDEX of the (one) file given to OUT and print its recipe")
    args = parser.parse_args()
    if args.write:
        data, recipe = mutate(Source.load(args.files[0]), int(args.write[0]), seed=args.seed)
        Path(args.write[1]).write_bytes(data)
        print("; ".join(recipe))
        raise SystemExit(0)
    shared = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
    files = args.files or [shared / "knight_1k.off", shared / "bumpy_sphere_2k.off", shared / "spot.obj",
                           shared / "tet" / "octopus_low_tet.mesh"]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        results = campaign(files, [args.mutants] * len(files), Path(tmp), seed=args.seed)
    bad, known = failures(results)
    print(f"{len(results)} mutants in {time.perf_counter() - t0:.1f} s: {histogram(results)}")
    for o in bad + known:
        print(("KNOWN " if o in known else "FAIL ") + o.describe())
