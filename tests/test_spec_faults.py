"""Specs under fault (issue 27): names that are no paths, values of the wrong kind, and
the paths every planner and campaign writes checked to lie inside ``--reports``."""

from __future__ import annotations

import pytest

from trajbench.paper.spec import SpecError, load_spec, parse_spec
from trajbench.paths import OutsideRootError, inside


def row(**extra):
    return {"name": "mine", "model": "constant_velocity", "tables": ["table1_compare"], **extra}


@pytest.mark.parametrize(
    "name",
    ["../robot/constant_velocity", "/tmp/elsewhere", "a/b", "..", ".retired", "x..y", "", 5],
)
def test_a_row_name_is_an_identifier_not_a_path(name):
    with pytest.raises(SpecError, match="name"):
        parse_spec({"row": [row(name=name)]})


def test_paths_made_from_names_stay_inside_reports(tmp_path):
    from trajbench.bench.run_eval import EvalSpec
    from trajbench.paper.paper_jobs import Job
    from trajbench.train.campaign import Run

    reports = tmp_path / "reports"
    assert inside(reports / "runs" / "x", reports) == reports / "runs" / "x"
    for bad in (Run("m", "eth", 0, folder="../../x"), Run("/abs", "eth", 0)):
        with pytest.raises(OutsideRootError, match="outside"):
            bad.dir(reports)
    job = Job("../robot/constant_velocity", "eth_ucy", EvalSpec(model="constant_velocity"))
    with pytest.raises(OutsideRootError, match="outside"):
        job.path(reports)
    with pytest.raises(OutsideRootError, match="outside"):
        Job("x", "eth_ucy", EvalSpec(model="m"), folder="/abs").path(reports)


def test_campaign_refuses_a_spec_row_that_would_train_outside_reports(tmp_path, capsys):
    from trajbench.cli.cli import main

    spec = tmp_path / "s.toml"
    spec.write_text(
        '[[row]]\nname = "../../escaped"\nmodel = "social_stgcnn"\ntables = ["table1_compare"]\n'
        '[row.train]\nscenes = ["eth"]\nconfig = {epochs = 1}\n'
    )
    reports = tmp_path / "reports"
    with pytest.raises(SystemExit, match=r"s\.toml, row 1 .*name '\.\./\.\./escaped'"):
        main(["campaign", "run", "--spec", str(spec), "--reports", str(reports)])
    assert not (tmp_path / "escaped").exists() and not reports.exists()


def test_load_spec_names_the_file(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text('[[row]]\nname = "../x"\nmodel = "constant_velocity"\ntables = ["robot"]\n')
    with pytest.raises(SpecError, match=r"s\.toml, row 1 .*name '\.\./x'"):
        load_spec(bad)
