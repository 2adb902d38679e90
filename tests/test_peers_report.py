"""experiments/peers/report.py's Markdown, made again from the committed peer reports' JSON: no training, no peers
extra."""
import sys
from pathlib import Path

import pytest

from auvjax import files

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from peers.report import markdown  # noqa: E402

COMMITTED = ["bench_peers", "bench_peers_setups/sbx_setup_seeds916", "bench_peers_setups/sbx_common_clock_seeds920"]


@pytest.mark.parametrize("name", COMMITTED)
def test_markdown_keeps_the_committed_reports_tables(name):
    """Past its header (now the shared one: command, provenance line, backend and versions) the report is the
    committed .md line for line: every table, row and heading. Catches two columns swapped (the reduction of means
    and the median reduction), a row per library where one per seed belongs, the paired table's pooled row dropped."""
    path = ROOT / "experiments/results" / f"{name}.json"
    report = files.read_json(path)
    new, old = markdown(report).splitlines(), path.with_suffix(".md").read_text().splitlines()
    assert new[:3] == [old[0], "", f"Command: `{report['command']}`  "] and new[3].startswith("Commit `")
    assert new[4].startswith("Backend `cpu`; versions: sbx-rl ") and new[5:] == old[3:]
