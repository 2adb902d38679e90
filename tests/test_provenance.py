"""`auvjax.provenance.record` (commit, dirty tree, machine, versions) and `auvjax.report` (the one results writer and
the Markdown pieces), on throwaway git repositories in tmp_path."""
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from auvjax import provenance, report

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(repo, *args):
    subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True,
                   capture_output=True)


@pytest.fixture
def repo(tmp_path):
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("one\n")
    (tmp_path / "experiments" / "results").mkdir(parents=True)
    (tmp_path / "experiments" / "results" / "r.json").write_text("{}")
    _git(tmp_path, "add", "a.txt", "experiments")
    _git(tmp_path, "commit", "-q", "-m", "first")
    return tmp_path


def test_record_has_every_field_with_its_type():
    """The package's own record: a 40-hex commit (this checkout is a git repository) or null, a bool or null, the
    machine and the six versions as strings. Catches a field renamed or dropped, the commit left with its newline,
    the core count as a string."""
    rec = provenance.record()
    assert set(rec) == {"commit", "dirty", "machine", "versions"}
    assert rec["commit"] is None or (len(rec["commit"]) == 40 and int(rec["commit"], 16) >= 0)
    assert rec["dirty"] is None or isinstance(rec["dirty"], bool)
    assert set(rec["machine"]) == {"cpu", "isa", "cores", "platform"}
    assert isinstance(rec["machine"]["cores"], int) and isinstance(rec["machine"]["platform"], str)
    assert set(rec["versions"]) == {"python", "jax", "jaxlib", "flax", "optax", "numpy"}
    assert all(isinstance(v, str) for v in rec["versions"].values())
    assert json.loads(json.dumps(rec)) == rec


def test_vector_isa_is_the_widest_extension_in_the_flags():
    """AVX-512 where its foundation flag is there, else AVX2, ...; none from a CPU without the flags line. Catches the
    narrowest extension reported (every x86 CPU has SSE), a flag matched as a substring of another (avx512f in
    avx512fp16 alone, avx in avx_vnni), and the model name line read for the flags."""
    info = lambda flags: f"processor\t: 0\nmodel name\t: AMD EPYC avx512f\nflags\t\t: {flags}\n"
    assert provenance.vector_isa(info("fpu sse4_2 avx avx2 avx512f avx512bw")) == "AVX512"
    assert provenance.vector_isa(info("fpu sse4_2 avx avx2 avx_vnni avx512fp16")) == "AVX2"
    assert provenance.vector_isa(info("fpu sse4_2 avx_vnni")) == "SSE4_2"
    assert provenance.vector_isa("processor\t: 0\nmodel name\t: avx512f\n") is None
    assert provenance.record()["machine"]["isa"] == provenance.vector_isa()


@needs_git
def test_commit_is_the_repositorys_head_and_a_changed_file_makes_it_dirty(repo):
    """A clean tree is not dirty, an edited tracked file is; a new untracked file (a run's own output) and a rewritten
    committed result under experiments/results/ are not. Catches the dirty flag read the wrong way round, untracked
    files counted, the results folder not excluded."""
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    clean = provenance.record(repo)
    assert (clean["commit"], clean["dirty"]) == (head, False)
    (repo / "results.json").write_text("{}")
    (repo / "experiments" / "results" / "r.json").write_text('{"again": 1}')
    assert provenance.record(repo / "experiments")["dirty"] is False
    (repo / "a.txt").write_text("two\n")
    assert provenance.record(repo)["dirty"] is True


def test_no_git_or_no_repository_gives_nulls_and_never_fails(tmp_path, monkeypatch):
    """Outside a repository, and with no git on PATH, commit and dirty are null and the machine is still there.
    Catches a missing git raising FileNotFoundError, an error exit read as a commit."""
    outside = provenance.record(tmp_path)
    assert (outside["commit"], outside["dirty"]) == (None, None) and outside["machine"]["cores"]
    monkeypatch.setenv("PATH", str(tmp_path))
    assert (provenance.record()["commit"], provenance.record()["dirty"]) == (None, None)


def test_write_stamps_provenance_and_the_markdown_sees_it(tmp_path):
    """`report.write`: the JSON gains the provenance block (arrays as lists), the .md beside it is made from the stamped
    result; a rebuild that passes an earlier result's block keeps it. Catches the markdown given the unstamped result,
    the block left out of the JSON, a rebuild stamped with the rebuilding commit."""
    md = lambda res: report.document(report.header("T", "cmd", prov=res["provenance"]))
    stamped = report.write(tmp_path / "r.json", {"x": np.arange(3)}, md)
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved == stamped and saved["x"] == [0, 1, 2] and set(saved["provenance"]) >= {"commit", "machine"}
    text = (tmp_path / "r.md").read_text()
    assert text.startswith("# T\n\nCommand: `cmd`  \nCommit ") and saved["provenance"]["machine"]["platform"] in text
    assert report.unstamped(saved) == {"x": [0, 1, 2]}
    earlier = provenance.backfilled({}, "0" * 40)
    assert report.write(tmp_path / "again.json", saved, prov=earlier)[report.KEY] == earlier


def test_markdown_pieces():
    """The table's separator has one cell per column, the header breaks every line but the last, a dirty record says
    so. Catches a separator one cell short, a hard break on the last header line, the dirty flag not shown."""
    assert report.table(["a", "b"], [[1, 2.5]]) == ["| a | b |", "|---|---|", "| 1 | 2.5 |"]
    prov = {"commit": "0123456789abcdef", "dirty": True, "machine": {"cpu": "C", "cores": 2, "platform": "P"}}
    assert report.header("T", "c", "d", prov=prov) == [
        "# T", "", "Command: `c`  ", "Commit `0123456789` + uncommitted changes; machine: C, 2 cores (P).  ", "d", ""]
    assert report.header("T", None) == ["# T", ""]
    assert report.document(["a", "", ""]) == "a\n"


@needs_git
def test_backfill_appends_a_marked_block_in_the_files_layout(repo):
    """A compact results JSON committed before another commit gains, at the end, a block with the commit that changed
    it (not HEAD), dirty unknown, the machine from its `environment`; every earlier byte stays; a second call (or a
    file with a real record) writes nothing. Catches HEAD taken for the file's commit, dirty claimed False, the
    layout changed, an existing block overwritten."""
    path = repo / "experiments" / "results" / "old.json"
    text = '{"x":[1.2345678901,2],"environment":{"cpu_model":"C","cpu_count":2,"python":"3.11","jax":"0.1"}}\n'
    path.write_text(text)
    _git(repo, "add", str(path))
    _git(repo, "commit", "-q", "-m", "data")
    data_commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                                 text=True).stdout.strip()
    (repo / "a.txt").write_text("later\n")
    _git(repo, "commit", "-q", "-am", "later")
    block = provenance.backfill(path)
    assert (block["commit"], block["dirty"], block["machine"]) == (data_commit, None,
                                                                    {"cpu": "C", "cores": 2, "platform": None})
    assert block["versions"]["jax"] == "0.1" and block["versions"]["flax"] is None and block["backfilled"]
    new = path.read_text()
    assert new.startswith(text[:-2] + ',"provenance":{"commit":') and json.loads(new)["provenance"] == block
    assert provenance.backfill(path) is None and path.read_text() == new
    line = report.provenance_line(block)
    assert line == (f"Commit `{data_commit[:10]}` (backfilled: the last commit that changed the file); "
                    "machine: C, 2 cores.")


def test_backfilled_reads_the_machine_a_result_states():
    """A result with only `"cpu": "NAME, N cores"` (kill_resume's) gives that CPU and count; a `versions` block
    (bench_peers') wins over `environment` for a package; nothing recorded gives nulls. Catches the stated CPU
    ignored, the core count left a string."""
    assert provenance.backfilled({"cpu": "AMD EPYC, 2 cores"}, "c")["machine"] == {
        "cpu": "AMD EPYC", "cores": 2, "platform": None}
    both = provenance.backfilled({"environment": {"jax": "1"}, "versions": {"jax": "2", "optax": "3"}}, None)
    assert (both["versions"]["jax"], both["versions"]["optax"], both["commit"]) == ("2", "3", None)
    bare = provenance.backfilled({}, "c")
    assert bare["machine"] == {"cpu": None, "cores": None, "platform": None}
    assert set(bare["versions"].values()) == {None}


def test_every_committed_results_json_has_provenance_with_a_commit():
    """Every results JSON in experiments/results/ (the committed ones where git lists them) has a provenance block
    naming a 40-hex commit. Catches a study that writes its JSON with plain json.dump instead of `report.write`."""
    root = Path(provenance.__file__).resolve().parents[1]
    listed = subprocess.run(["git", "-C", str(root), "ls-files", "--", f"{provenance.RESULTS}/*.json"],
                            capture_output=True, text=True).stdout.split() if shutil.which("git") else []
    paths = [root / p for p in listed] or sorted((root / provenance.RESULTS).rglob("*.json"))
    assert paths
    commit = lambda p: str((json.loads(p.read_text()).get(report.KEY) or {}).get("commit"))
    lacking = [str(p.relative_to(root)) for p in paths if not re.fullmatch(r"[0-9a-f]{40}", commit(p))]
    assert not lacking, f"results without a provenance commit (write them with auvjax.report.write): {lacking}"
