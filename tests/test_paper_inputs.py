"""Issue 16 items 2-3: `paper` reads only the results its plan names, and loudly.

A copy of a result, an ad-hoc eval output or a result with the wrong model must not
change a published cell; an unreadable planned result is an error naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import paper_spec
from test_paper import _checkpoint, _result

from trajbench.cli.cli import main


@pytest.fixture(autouse=True)
def _paper_spec(tmp_path: Path) -> None:
    paper_spec(tmp_path, tmp_path / "reports")  # the reports folders these tests make


SPEC = "reports/runs/cvae_stgcnn.z20/{scene}/seed%d/best"


def _reports(tmp_path: Path) -> Path:
    reports = tmp_path / "reports"
    paper_spec(reports)  # the paper's rows, as reports/paper.toml gives them
    eth = reports / "results" / "eth_ucy"
    for seed, base in ((0, 0.44), (1, 0.46)):
        for scene in ("eth", "hotel", "univ", "zara1", "zara2"):
            _checkpoint(reports, "cvae_stgcnn.z20", scene, seed)
        r = _result("cvae_stgcnn.z20", SPEC % seed, base, train_seed=seed)
        r.config["paper_job"]["name"] = f"cvae_stgcnn.z20.seed{seed}"
        r.save(eth / f"cvae_stgcnn.z20.seed{seed}.json")
    return reports


def _render(reports: Path, out: Path, capsys) -> tuple[int, str]:
    args = ["paper", "--reports", str(reports), "--out", str(out), "--only", "tables"]
    rc = main([*args, "--data-root", str(reports / "no-data")])
    return rc, capsys.readouterr().err


def _table1(out: Path) -> str:
    return (out / "tables" / "table1_compare.md").read_text("utf-8")


def test_an_unplanned_file_is_reported_and_not_used(tmp_path: Path, capsys) -> None:
    reports = _reports(tmp_path)
    assert _render(reports, tmp_path / "clean", capsys)[0] == 0
    eth = reports / "results" / "eth_ucy"
    seed0 = json.loads((eth / "cvae_stgcnn.z20.seed0.json").read_text())
    # a copy of a result, and an ad-hoc `eval --output` with other numbers
    (eth / "cvae_stgcnn.z20.seed0 (copy).json").write_text(json.dumps(seed0))
    adhoc = _result("cvae_stgcnn.z20", SPEC % 0, 0.10, train_seed=0)
    adhoc.config = {}
    adhoc.save(eth / "my_check.json")
    rc, err = _render(reports, tmp_path / "dirty", capsys)
    assert rc == 0
    assert _table1(tmp_path / "dirty") == _table1(tmp_path / "clean")
    assert "my_check.json" in err and "unplanned" in err
    assert "cvae_stgcnn.z20.seed0 (copy).json" in err


@pytest.mark.parametrize(
    "change, expected",
    [
        (lambda d: d.update(model="social_stgcnn"), "model"),
        (lambda d: d["scenes"][0]["metrics"].update(ade=-0.5), "ade"),
        (lambda d: d["scenes"][0]["metrics"].update(miss_rate=1.5), "miss_rate"),
        (lambda d: d["scenes"][0]["metrics"].update(fde="1.0"), "fde"),
        (lambda d: d["scenes"][0]["metrics"].update(fde=[1.0]), "fde"),
        (lambda d: d["config"]["paper_job"].update(name="cvae_stgcnn.z20.seed1"), "job"),
    ],
)
def test_a_wrong_planned_result_is_an_error_naming_the_file(
    tmp_path: Path, capsys, change, expected
) -> None:
    reports = _reports(tmp_path)
    path = reports / "results" / "eth_ucy" / "cvae_stgcnn.z20.seed0.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    rc, err = _render(reports, tmp_path / "out", capsys)
    lines = err.strip().splitlines()
    assert rc != 0 and "cvae_stgcnn.z20.seed0.json" in lines[-1] and expected in lines[-1]
    assert "Traceback" not in err


@pytest.mark.parametrize("content", ["", '{"model": "cvae', "\x00garbage", "{}", "[1, 2]", '"s"'])
def test_an_unreadable_planned_result_is_an_error_not_a_dropped_seed(
    tmp_path: Path, capsys, content: str
) -> None:
    reports = _reports(tmp_path)
    path = reports / "results" / "eth_ucy" / "cvae_stgcnn.z20.seed1.json"
    path.write_text(content)
    rc, err = _render(reports, tmp_path / "out", capsys)
    assert rc != 0 and "cvae_stgcnn.z20.seed1.json" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "tables" / "table1_compare.md").exists()


def test_recompute_replaces_an_unreadable_result_and_says_so(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    from test_paper import _synthetic_data

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    path = reports / "results" / "eth_ucy" / "constant_velocity.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"model": "constant_vel')  # truncated
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
            "--only", "results", "--protocols", "eth_ucy", "--rows", "constant_velocity",
            "--metrics", "ade,fde", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"recomputing {path}: the stored result cannot be read" in out
    assert json.loads(path.read_text())["model"] == "constant_velocity"


def test_a_preview_renders_the_runs_still_training(tmp_path: Path, capsys) -> None:
    reports = _reports(tmp_path)
    for scene in ("eth", "hotel", "univ", "zara1", "zara2"):
        _checkpoint(reports, "cvae_stgcnn.z20", scene, 2, done=False)  # still training
    r = _result("cvae_stgcnn.z20", SPEC % 2, 0.90, train_seed=2)
    r.config["paper_job"]["name"] = "cvae_stgcnn.z20.seed2"
    r.save(reports / "results" / "eth_ucy" / "cvae_stgcnn.z20.seed2.json")
    rc, err = _render(reports, tmp_path / "final", capsys)
    assert rc == 0 and "cvae_stgcnn.z20.seed2.json is not used" in err
    assert "trained (2 seeds)" in _table1(tmp_path / "final")
    args = ["paper", "--reports", str(reports), "--out", str(tmp_path / "preview")]
    assert main([*args, "--only", "tables", "--unfinished", "--data-root", "x"]) == 0
    assert "trained (3 seeds)" in _table1(tmp_path / "preview")


@pytest.mark.parametrize(
    "content", ["", "[1, 2]", '"s"', "{}", '{"schema_version": 1, "scenes": "x"}', "\xff"]
)
def test_loading_any_malformed_result_is_a_value_error_naming_it(tmp_path: Path, content):
    from trajbench.protocols.results import EvalResult

    path = tmp_path / "r.json"
    path.write_bytes(content.encode("latin-1"))
    with pytest.raises(ValueError, match=r"r\.json: unreadable result"):
        EvalResult.load(path)
