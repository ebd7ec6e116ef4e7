"""Filter documentation generated from the registry, the one source of truth (STYLE.md, PyMeshLab).

:func:`filter_table_markdown` is the README's filter table, kept between the markers
:data:`BEGIN_MARKER` and :data:`END_MARKER` (a test compares them); ``meshparam list`` prints
:func:`filter_table_text`, ``--format json`` :func:`filters_as_json`; ``meshparam describe NAME``
prints :func:`describe_text`.
"""
from __future__ import annotations

import textwrap

from .spec import FilterSpec, format_value, json_value

__all__ = ["BEGIN_MARKER", "END_MARKER", "describe_text", "filter_as_json", "filter_table_markdown",
           "filter_table_text", "filters_as_json", "readme_block"]

BEGIN_MARKER = "<!-- filters:begin -->"
END_MARKER = "<!-- filters:end -->"


def _specs():
    from .registry import list_filters

    return list_filters()


def _param_cell(p) -> str:
    rng = f", {_range_words(p)}" if p.range else ""
    return f"`{p.name}`: {p.type_text} = `{format_value(p.default)}`{rng}"


def _range_words(p) -> str:
    if p.kind in ("length", "percentage"):
        return f"percent in {p.range.text()}"
    return f"in {p.range.text()}"


def _md(text: str) -> str:
    return text.replace("|", "\\|")


def filter_table_markdown() -> str:
    """The README filter table (GitHub markdown), one row per filter, sorted by name.

    Returns
    -------
    str
        Ends with a newline; paste it between :data:`BEGIN_MARKER` and :data:`END_MARKER` (or use
        :func:`readme_block`).
    """
    rows = ["| filter | what it does | parameters (type = default, range) | preconditions |",
            "|---|---|---|---|"]
    for spec in _specs():
        params = "<br>".join(_md(_param_cell(p)) for p in spec.parameters.values()) or "none"
        pre = "<br>".join(_md(p.text) for p in spec.preconditions) or "none"
        rows.append(f"| `{spec.name}` | {_md(spec.summary)} | {params} | {pre} |")
    return "\n".join(rows) + "\n"


def readme_block() -> str:
    """:func:`filter_table_markdown` between the README markers, ready to paste."""
    return f"{BEGIN_MARKER}\n{filter_table_markdown()}{END_MARKER}\n"


def filter_table_text() -> str:
    """Plain-text listing for ``meshparam list``: each filter, its summary and its parameters."""
    lines = []
    for spec in _specs():
        lines.append(spec.name)
        lines.extend(textwrap.wrap(spec.summary, width=96, initial_indent="    ", subsequent_indent="    "))
        for p in spec.parameters.values():
            lines.append(f"    --{p.name.replace('_', '-')}  {p.type_text} = {format_value(p.default)}")
        lines.append("")
    return "\n".join(lines)


def filter_as_json(spec: FilterSpec) -> dict:
    """One filter as JSON-ready data: name, category, summary, parameters, preconditions, docstring."""
    return {
        "name": spec.name,
        "category": spec.category,
        "summary": spec.summary,
        "parameters": [{"name": p.name, "type": p.type_text, "kind": p.kind, "default": json_value(p.default),
                        "choices": list(p.choices) or None,
                        "range": None if p.range is None else p.range.text(),
                        "description": p.description} for p in spec.parameters.values()],
        "preconditions": [p.text for p in spec.preconditions],
        "doc": spec.doc,
    }


def filters_as_json() -> list[dict]:
    """Every filter as :func:`filter_as_json` data, sorted by name."""
    return [filter_as_json(spec) for spec in _specs()]


def describe_text(spec: FilterSpec) -> str:
    """``meshparam describe NAME``: the name, the preconditions, the parameters as command-line options
    with types, defaults and ranges, then the whole docstring."""
    lines = [spec.name, "=" * len(spec.name), "", spec.summary, ""]
    lines.append("Preconditions: " + ("; ".join(p.text for p in spec.preconditions) or "none"))
    lines.append("")
    lines.append("Parameters (meshparam apply %s IN OUT --PARAMETER VALUE):" % spec.name)
    for p in spec.parameters.values():
        rng = f", {_range_words(p)}" if p.range else ""
        lines.append(f"  --{p.name.replace('_', '-')}  {p.type_text}, default {format_value(p.default)}{rng}")
        lines.extend(textwrap.wrap(p.description, width=92, initial_indent="      ", subsequent_indent="      "))
    if not spec.parameters:
        lines.append("  none")
    doc = spec.doc.strip()
    if doc.startswith(spec.summary.strip()):  # the summary is the docstring's first line: not twice
        doc = doc[len(spec.summary.strip()):].strip()
    if doc:
        lines.extend(["", doc])
    lines.append("")
    return "\n".join(lines)
