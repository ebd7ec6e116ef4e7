"""The README's filter table is generated from the registry (STYLE.md: one source of truth).

README.md holds the output of :func:`meshparam.filters.docs.filter_table_markdown` between the markers
``<!-- filters:begin -->`` and ``<!-- filters:end -->``; this test fails when the registry changed and
the README was not regenerated (``meshparam list --format md``), and is skipped while the markers are absent.
"""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pymeshlab")

from meshparam.filters.docs import BEGIN_MARKER, END_MARKER, filter_table_markdown  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_filter_block() -> str:
    if not README.is_file():
        pytest.skip(f"no README.md at {README}")
    text = README.read_text(encoding="utf-8")
    if BEGIN_MARKER not in text or END_MARKER not in text:
        pytest.skip(f"README.md has no {BEGIN_MARKER} ... {END_MARKER} block yet; paste the output of "
                    "'meshparam list --format md' (meshparam.filters.docs.readme_block()) there")
    start = text.index(BEGIN_MARKER) + len(BEGIN_MARKER)
    end = text.index(END_MARKER, start)
    return text[start:end]


def test_readme_filter_table_is_current():
    block = readme_filter_block()
    expected = filter_table_markdown()
    assert block.strip() == expected.strip(), (
        "README.md's filter table is out of date: replace the block between the markers with the output of "
        "'meshparam list --format md'")


def test_table_has_one_row_per_filter():
    from meshparam.filters import filter_names

    rows = [line for line in filter_table_markdown().splitlines() if line.startswith("| `")]
    assert [row.split("`")[1] for row in rows] == filter_names()


def test_cli_help_of_one_filter_and_of_run(capsys):
    from meshparam.filters.pipeline import shipped_pipelines
    from meshparam.filters.registry import get_filter

    from meshparam.cli import main

    spec = get_filter("generate_hollow_shell")
    assert main(["apply", "generate_hollow_shell", "--help"]) == 0
    out = capsys.readouterr().out
    for name in spec.parameters:  # every parameter with its type and default
        assert f"--{name.replace('_', '-')}  " in out
    assert out.count(spec.summary) == 1
    assert main(["describe", "generate_hollow_shell"]) == 0
    assert capsys.readouterr().out.count(spec.summary) == 1
    assert main(["apply", "no_such_filter", "--help"]) == 2
    assert "unknown filter" in capsys.readouterr().err
    assert main(["run", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in shipped_pipelines():
        assert name in text
