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


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"row": [row(seeds=[0, 0])]}, r"row 1 .*seeds names 0 twice"),
        ({"row": [row(seeds=[-1])]}, r"seeds must be .*whole numbers >= 0, got \[-1\]"),
        ({"row": [row(seeds=[True])]}, r"seeds must be .*whole numbers >= 0, got \[True\]"),
        ({"row": [row(train={"seeds": [1, 1]})]}, r"train\.seeds names 1 twice"),
        ({"row": [row(train={"scenes": ["eth", "eth"]})]}, r"train\.scenes names 'eth' twice"),
        ({"row": [row(train={"scenes": []})]}, r"train\.scenes must be a non-empty list"),
        ({"row": [row(train={"scenes": "eth"})]}, r"train\.scenes must be a non-empty list"),
        ({"row": [row(scenes=["eth", "eth"])]}, r"scenes names 'eth' twice"),
        ({"row": [row(tables=[1])]}, r"row 1 .*unknown table 1; expected table1_compare"),
        ({"row": [row(tables=["robot", "robot"])]}, r"tables names 'robot' twice"),
        ({"row": [1, 2]}, r"spec, row 1: a row is a table"),
        ({"row": {"name": "x"}}, r"expected at least one \[\[row\]\] table"),
        ({"row": [row(weights=5)]}, r"row 1 .*weights must be .*\(a string\), got 5"),
        ({"row": [row(options={"heading_std_deg": "wide"})]}, r"row 'mine'.*heading_std_deg"),
        ({"row": [row(model="constant_velocity_sampled", options={"heading_std_deg": "wide"})]},
         r"row 'mine': model 'constant_velocity_sampled' with options .*'wide'.*: must be real"),
        ({"reference": 5, "row": [row()]}, r'reference must be "paper" or a TOML file'),
    ],
)  # fmt: skip
def test_spec_values_of_the_wrong_kind_are_named(doc, message):
    with pytest.raises(SpecError, match=message):
        parse_spec(doc, check_models=True)


def test_a_spec_that_is_not_utf8_names_the_file(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_bytes(b'[[row]]\nname = "caf\xe9"\n')
    with pytest.raises(SpecError, match=r"s\.toml: not UTF-8"):
        load_spec(bad)
