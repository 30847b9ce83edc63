"""``paper`` under fault (issue 27): a foreign spec does not overwrite the default reports
folder, and a render without data keeps the figures it cannot redraw."""

from __future__ import annotations

import json
from dataclasses import asdict

from trajbench.cli.cli import main
from trajbench.paper.paper import FigureEntry
from trajbench.paper.paper_figures import keep_published

SPEC = '[[row]]\nname = "mine"\nmodel = "constant_velocity"\ntables = ["table1_compare"]\n'


def test_a_foreign_spec_does_not_rerender_the_default_reports(tmp_path, capsys):
    reports = tmp_path / "reports"
    reports.mkdir()
    (reports / "paper.toml").write_text(SPEC.replace("mine", "the_papers"))  # the folder's own
    (tmp_path / "mine.toml").write_text(SPEC)
    args = ["paper", "--spec", str(tmp_path / "mine.toml"), "--reports", str(reports),
            "--only", "tables,readme", "--data-root", str(tmp_path / "no-data")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "mine.toml is not" in err and "--out" in err and "--force" in err
    assert not (reports / "README.md").exists() and not (reports / "tables").exists()


def test_a_render_without_data_keeps_the_published_data_figures(tmp_path):
    published = tmp_path / "reports"
    (published / "figures").mkdir(parents=True)
    old = [FigureEntry("qualitative", "Q", "(eth, frame 8900)"), FigureEntry("robot_windows", "R")]
    (published / "figures" / "index.json").write_text(json.dumps([asdict(e) for e in old]))
    (published / "figures" / "qualitative.png").write_bytes(b"png")
    new = [
        FigureEntry("qualitative", "Q", "the data root is missing", written=False),
        FigureEntry("robot_windows", "R", "no pamela/ folder in the data root", written=False),
        FigureEntry("reliability", "Rel"),
    ]
    entries, kept = keep_published(new, published)
    assert kept == ["qualitative"]  # robot_windows has no file left to keep
    assert entries[0] == old[0] and entries[1] == new[1] and entries[2] == new[2]
