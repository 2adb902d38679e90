"""Give committed results JSONs written before `auvjax.provenance.record()` existed a provenance block marked
`backfilled` (the last commit that changed the file; the machine and versions only as far as the file records them).

    python experiments/backfill_provenance.py [PATH ...]

Without PATH: every JSON under experiments/results/ whose top level has no `provenance` key. Every other byte of
each file stays as it was; a file that already has a block is left alone. Prints one line per file written.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from auvjax import provenance  # noqa: E402


def main(argv=None) -> int:
    """Backfill the named files (default: every results JSON) and print what was written."""
    argv = sys.argv[1:] if argv is None else argv
    paths = [Path(p) for p in argv] or sorted((ROOT / provenance.RESULTS).rglob("*.json"))
    for path in paths:
        block = provenance.backfill(path)
        if block is not None:
            print(f"{path}: commit {block['commit']}, machine {block['machine']['cpu']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
