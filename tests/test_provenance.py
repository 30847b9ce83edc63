"""Provenance: which local changes make a result's code version 'dirty'."""

from __future__ import annotations

import subprocess
from pathlib import Path

from trajbench.bench.provenance import git_state


def _git(repo: Path, *args: str) -> None:
    ident = ["-c", "user.name=t", "-c", "user.email=t@example.org"]
    subprocess.run(["git", *ident, *args], cwd=repo, check=True, capture_output=True)


def test_changed_outputs_are_not_dirty_but_changed_code_is(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "src" / "pkg").mkdir(parents=True)
    (repo / "reports" / "runs").mkdir(parents=True)
    (repo / "src" / "pkg" / "a.py").write_text("x = 1\n")
    (repo / "reports" / "runs" / "history.jsonl").write_text("{}\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "first")
    clean = git_state(repo / "src" / "pkg")
    assert len(clean["commit"]) == 40 and clean["dirty"] is False and clean["dirty_files"] == []

    (repo / "reports" / "runs" / "history.jsonl").write_text("{}\n{}\n")  # a run writing
    (repo / "src" / "pkg" / "new.py").write_text("")  # untracked files are not counted
    assert git_state(repo / "src" / "pkg")["dirty"] is False

    (repo / "src" / "pkg" / "a.py").write_text("x = 2\n")
    state = git_state(repo / "src" / "pkg")
    assert state["dirty"] is True and state["dirty_files"] == ["src/pkg/a.py"]


def test_outside_a_repository_the_commit_is_unknown(tmp_path: Path) -> None:
    assert git_state(tmp_path) == {"commit": "unknown", "dirty": None}


def test_the_report_names_the_changed_code_files() -> None:
    from trajbench.reports.provenance import _commit_text

    text = _commit_text({"commit": "abc", "dirty": True, "dirty_files": ["src/a.py", "b.toml"]})
    assert text == "`abc` (working tree had uncommitted changes: `src/a.py`, `b.toml`)"
    assert _commit_text({"commit": "abc", "dirty": False, "dirty_files": []}) == "`abc`"


def test_every_record_names_the_data_pipeline() -> None:
    from trajbench.bench.provenance import provenance
    from trajbench.datasets import PIPELINE_VERSION
    from trajbench.reports.provenance import data_pipeline

    prov = provenance(config={}, data_sha256={}, seeds=[0])
    assert prov["data_pipeline"] == PIPELINE_VERSION == 2 and data_pipeline(prov) == 2
    assert data_pipeline({"commit": "abc"}) == 1  # made before the version existed
