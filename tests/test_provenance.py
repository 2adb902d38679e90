"""`auvjax.provenance.record` (commit, dirty tree, machine, versions) and `auvjax.report` (the one results writer and
the Markdown pieces), on throwaway git repositories in tmp_path."""
import json
import shutil
import subprocess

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
    assert set(rec["machine"]) == {"cpu", "cores", "platform"}
    assert isinstance(rec["machine"]["cores"], int) and isinstance(rec["machine"]["platform"], str)
    assert set(rec["versions"]) == {"python", "jax", "jaxlib", "flax", "optax", "numpy"}
    assert all(isinstance(v, str) for v in rec["versions"].values())
    assert json.loads(json.dumps(rec)) == rec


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
    result. Catches the markdown given the unstamped result, the block left out of the JSON."""
    md = lambda res: report.document(report.header("T", "cmd", prov=res["provenance"]))
    stamped = report.write(tmp_path / "r.json", {"x": np.arange(3)}, md)
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved == stamped and saved["x"] == [0, 1, 2] and set(saved["provenance"]) >= {"commit", "machine"}
    text = (tmp_path / "r.md").read_text()
    assert text.startswith("# T\n\nCommand: `cmd`  \nCommit ") and saved["provenance"]["machine"]["platform"] in text
    assert report.unstamped(saved) == {"x": [0, 1, 2]}


def test_markdown_pieces():
    """The table's separator has one cell per column, the header breaks every line but the last, a dirty record says
    so. Catches a separator one cell short, a hard break on the last header line, the dirty flag not shown."""
    assert report.table(["a", "b"], [[1, 2.5]]) == ["| a | b |", "|---|---|", "| 1 | 2.5 |"]
    prov = {"commit": "0123456789abcdef", "dirty": True, "machine": {"cpu": "C", "cores": 2, "platform": "P"}}
    assert report.header("T", "c", "d", prov=prov) == [
        "# T", "", "Command: `c`  ", "Commit `0123456789` + uncommitted changes; machine: C, 2 cores (P).  ", "d", ""]
    assert report.header("T", None) == ["# T", ""]
    assert report.document(["a", "", ""]) == "a\n"
