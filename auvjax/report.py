"""Results files and their Markdown reports: one writer that stamps provenance, and the pieces every report shares.

`write(path, result, markdown)` is how a results JSON is written (the CLIs' eval.json, metrics.json, sweep.json,
`auvjax.bench`'s reports, every study in experiments/): the result gains a top-level `"provenance"` block
(`auvjax.provenance.record()`: commit, dirty tree, machine, versions), NumPy arrays become lists, the JSON is
strict and atomic (`auvjax.files`), and `markdown(stamped_result)`, when given, is written beside it as `.md`.
A study's committed result is written `compact` (no whitespace, `DIGITS` significant digits), which keeps the
committed results small and a regeneration the size of the file it replaces.
A report is built from `header` (title, command, provenance line, details), `table` and `paragraph`, joined by
`document`. Its figures are written by `write_figure` (or made bytes by `png`): PNGs quantized to a palette, which
keeps a plot's look at a fraction of the bytes (the committed results stay small), written atomically.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from auvjax import files, provenance

KEY = provenance.KEY
DIGITS = 6  # significant digits a study's committed JSON keeps (its reports print three; its intervals are wider)


def _lists(obj: Any) -> Any:
    """`obj` with every array of rank >= 1 as nested lists (`auvjax.files.finite_json` does the rest)."""
    if isinstance(obj, dict):
        return {k: _lists(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_lists(v) for v in obj]
    if getattr(obj, "ndim", 0) and hasattr(obj, "tolist"):
        return np.asarray(obj).tolist()
    return obj


def write(path: Path | str, result: dict, markdown: Callable[[dict], str] | None = None,
          prov: dict | None = None, compact: bool = False) -> dict:
    """Write `result` with its provenance (`prov`, default this run's `record()`: a report rebuilt from an earlier
    result passes that result's) as strict JSON to `path` (and `markdown` of it to the .md beside it); returns the
    stamped result. `compact` (a study's committed result) writes the JSON without whitespace and with `DIGITS`
    significant digits of every float."""
    path = Path(path)
    stamped = {**_lists(result), KEY: provenance.record() if prov is None else prov}
    if compact:
        files.write_compact_json(path, stamped, DIGITS)
    else:
        files.write_json(path, stamped)
    if markdown is not None:
        files.write_text(path.with_suffix(".md"), markdown(stamped))
    return stamped


def unstamped(result: dict) -> dict:
    """`result` without its provenance block (what a regeneration compares)."""
    return {k: v for k, v in result.items() if k != KEY}


def provenance_line(prov: dict | None) -> str | None:
    """'Commit `sha` (+ uncommitted changes); machine: CPU (ISA), N cores (platform).', None without a record; a
    backfilled record says so and leaves out the core count and platform it does not know (an older record, the
    vector ISA)."""
    if not prov:
        return None
    commit = "unknown" if prov.get("commit") is None else f"`{prov['commit'][:10]}`"
    if prov.get("dirty"):
        commit += " + uncommitted changes"
    if prov.get("backfilled"):
        commit += " (backfilled: the last commit that changed the file)"
    m = prov["machine"]
    cores = "" if m["cores"] is None else f", {m['cores']} cores"
    where = "" if m["platform"] is None else f" ({m['platform']})"
    isa = f" ({m['isa']})" if m.get("isa") else ""
    return f"Commit {commit}; machine: {m['cpu'] or 'unknown CPU'}{isa}{cores}{where}."


def header(title: str, command: str | None, *details: str, prov: dict | None = None) -> list[str]:
    """'# title', the command, the provenance line and `details` as one block of hard-broken lines, then a blank."""
    block = [f"Command: `{command}`"] if command else []
    block += [s for s in (provenance_line(prov), *details) if s]
    return [f"# {title}", ""] + ([s + "  " for s in block[:-1]] + block[-1:] + [""] if block else [])


def table(columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> list[str]:
    """A Markdown table: a header row, the separator, one line per row (cells as str, an empty one as '| |')."""
    def line(cells):
        return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"

    return [line(columns), "|" + "---|" * len(columns)] + [line(row) for row in rows]


def paragraph(*sentences: str) -> list[str]:
    """One paragraph (the sentences joined by spaces) and a blank line."""
    return [" ".join(s for s in sentences if s), ""]


def document(lines: Iterable[str]) -> str:
    """The report's text: the lines joined, ending in one newline."""
    return "\n".join(lines).rstrip("\n") + "\n"


def png(fig, dpi: int = 100, colors: int = 128) -> bytes:
    """`fig` (a matplotlib figure) as PNG bytes at `dpi`, quantized to a palette of `colors` colours."""
    from PIL import Image  # matplotlib's own dependency

    raw = io.BytesIO()
    fig.savefig(raw, format="png", dpi=dpi)
    raw.seek(0)
    out = io.BytesIO()
    Image.open(raw).convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(out, "PNG",
                                                                                                   optimize=True)
    return out.getvalue()


def write_figure(path: Path | str, fig, dpi: int = 100, colors: int = 128) -> None:
    """Write `fig` to `path` as `png(fig, dpi, colors)`, atomically."""
    files.write_bytes(Path(path), png(fig, dpi, colors))
