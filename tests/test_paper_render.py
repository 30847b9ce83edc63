"""Issue 16 item 10: a `paper` render is swapped in whole; a reader sees the old set or
the new one, never new tables beside an old README."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import paper_spec
from test_paper_inputs import _reports

from trajbench.cli.cli import main
from trajbench.paper import paper


@pytest.fixture(autouse=True)
def _paper_spec(tmp_path: Path) -> None:
    paper_spec(tmp_path, tmp_path / "reports")  # the reports folders these tests make


def _render(reports: Path) -> int:
    args = ["paper", "--reports", str(reports), "--only", "tables,readme"]
    return main([*args, "--data-root", str(reports / "no-data")])


def _snapshot(reports: Path) -> dict[str, bytes]:
    return {
        p.relative_to(reports).as_posix(): p.read_bytes()
        for p in [reports / "README.md", *sorted((reports / "tables").glob("*"))]
    }


def test_a_render_killed_midway_leaves_the_old_set(tmp_path: Path, monkeypatch) -> None:
    reports = _reports(tmp_path)
    assert _render(reports) == 0
    old = _snapshot(reports)
    path = reports / "results" / "eth_ucy" / "cvae_stgcnn.z20.seed0.json"
    doc = json.loads(path.read_text())
    doc["scenes"][0]["metrics"]["ade"] = 0.1234  # the next render differs
    path.write_text(json.dumps(doc))

    def killed(*a, **kw):
        raise KeyboardInterrupt  # stands for a kill after the tables were written

    monkeypatch.setattr(paper, "readme_text", killed)
    assert _render(reports) == 130
    assert _snapshot(reports) == old
    assert not list(reports.glob(".paper-render-*"))  # nothing half-done left behind
    monkeypatch.undo()
    assert _render(reports) == 0
    new = _snapshot(reports)
    assert new["tables/table1_compare.md"] != old["tables/table1_compare.md"]
    assert new["README.md"] != old["README.md"]  # the README quotes Table I


def test_an_interrupted_swap_is_finished_by_the_next_run(tmp_path: Path) -> None:
    from trajbench.paper import staging

    out = tmp_path / "out"
    stage = staging.new_stage(out)
    (stage / "tables").mkdir()
    (stage / "tables" / "a.md").write_text("new a\n")
    (stage / "README.md").write_text("new readme\n")
    (out / "README.md").write_text("old readme\n")
    files = staging.commit(stage)
    staging.move_one(stage, out, files[0])  # killed after the first move
    staging.recover(out)
    assert (out / "README.md").read_text() == "new readme\n"
    assert (out / "tables" / "a.md").read_text() == "new a\n"
    assert not stage.exists()
    # a stage without a commit record is a render that never finished: dropped
    other = staging.new_stage(out)
    (other / "README.md").write_text("half\n")
    staging.recover(out)
    assert not other.exists() and (out / "README.md").read_text() == "new readme\n"
