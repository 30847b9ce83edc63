"""Spread-matched and QMC variants of the ETH/UCY rows as planned jobs of ``paper``
(issue 18 item 4): their own folders, staleness keys, readers and table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from helpers import paper_spec

from trajbench.cli.cli import main
from trajbench.models.checkpoint import save_checkpoint
from trajbench.models.registry import create_model
from trajbench.paper import paper, paper_jobs
from trajbench.paper import plan as paper_plan
from trajbench.paper.inputs import ResultError
from trajbench.protocols.results import EvalResult


@pytest.fixture(autouse=True)
def _paper_spec(tmp_path: Path) -> None:
    paper_spec(tmp_path, tmp_path / "reports")  # the reports folders these tests make


SCENES = ("eth", "hotel", "univ", "zara1", "zara2")


def _checkpoint(reports: Path, model: str, scene: str, seed: int) -> None:
    net = create_model(model)
    save_checkpoint(reports / "runs" / model / scene / f"seed{seed}" / "best", net.state_dict(),
                    {"model_config": {}})  # fmt: skip


def _data(root: Path) -> None:
    """Five tiny scenes, val and test: three agents on curving lines for 25 frames."""
    for i, scene in enumerate(SCENES):
        for j, split in enumerate(("val", "test")):
            lines = []
            for f in range(25):
                for agent in range(3):
                    turn = 0.3 * math.sin(0.2 * f + agent + j)
                    x, y = 0.4 * f + agent, 0.1 * f * (agent - 1) + i + turn
                    lines.append(f"{10 * f}\t{agent + 1}\t{x:.4f}\t{y:.4f}")
            folder = root / "eth_ucy" / scene / split
            folder.mkdir(parents=True)
            (folder / f"{scene}.txt").write_text("\n".join(lines) + "\n")


def test_sampling_jobs_have_their_own_folders_and_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    for scene in ("eth", "hotel"):
        _checkpoint(tmp_path, "cvae_stgcnn.z20", scene, 0)
    _checkpoint(tmp_path, "social_stgcnn", "eth", 1)
    _checkpoint(tmp_path, "spp_cvae", "eth", 0)  # spread-matched only (paper.toml)
    plan = paper_plan.plan_jobs(tmp_path, tmp_path / "data", latent=False)
    variants = {(j.where, j.name): j for j in plan.jobs if j.folder in paper_jobs.SAMPLING_FOLDERS}
    assert sorted(variants) == [
        ("qmc", "constant_velocity_sampled"),
        ("qmc", "cvae_stgcnn.z20.seed0"),
        ("qmc", "social_stgcnn.seed1"),
        ("spread_matched", "constant_velocity_sampled"),
        ("spread_matched", "cvae_stgcnn.z20.seed0"),
        ("spread_matched", "social_stgcnn.seed1"),
        ("spread_matched", "spp_cvae.seed0"),
    ]
    spread = variants[("spread_matched", "cvae_stgcnn.z20.seed0")]
    assert spread.path(tmp_path) == tmp_path / "results/spread_matched/cvae_stgcnn.z20.seed0.json"
    assert spread.protocol == "eth_ucy" and spread.spec.sampler == "mc"
    assert list(spread.spec.scenes) == ["eth", "hotel"] and list(spread.spec.seeds) == [0]
    assert spread.temperature() == {"grid": [0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0],
                                    "criterion": "fde"}  # fmt: skip
    assert {"nll", "kde_nll", "ece", "ade", "fde"} <= set(spread.spec.metrics)
    qmc = variants[("qmc", "cvae_stgcnn.z20.seed0")]
    assert qmc.spec.sampler == "qmc" and qmc.grid is None
    assert list(qmc.spec.metrics) == ["ade", "fde", "ade_joint", "fde_joint"]
    assert variants[("qmc", "constant_velocity_sampled")].spec.seeds == [0, 1, 2, 3, 4]
    # a bare name selects the default job; the folder names the variants
    only = paper_plan.plan_jobs(tmp_path, tmp_path / "data", rows=["cvae_stgcnn.z20.seed0"])
    assert [(j.where, j.name) for j in only.jobs] == [
        ("eth_ucy", "cvae_stgcnn.z20.seed0"),
        ("eth_ucy", "cvae_stgcnn.z20.seed0.amd"),
    ]
    qmc_only = paper_plan.plan_jobs(tmp_path, tmp_path / "data", rows=["qmc/*"], latent=False)
    # latent jobs answer to the name the dry run prints (latent/<job>) as well as the bare one
    for glob in ("latent/cvae_stgcnn.z20.seed0.hotel", "*/cvae_stgcnn.z20*.hotel"):
        one = paper_plan.plan_jobs(tmp_path, tmp_path / "data", rows=[glob])
        assert [j.name for j in one.latent] == ["cvae_stgcnn.z20.seed0.hotel"], glob
    assert {j.where for j in qmc_only.jobs} == {"qmc"} and len(qmc_only.jobs) == 3
    expected = paper_plan.expected_results(tmp_path)
    for folder, extra in (("spread_matched", ["spp_cvae.seed0"]), ("qmc", [])):
        assert sorted(expected[folder]) == [
            "constant_velocity_sampled",
            "cvae_stgcnn.z20.seed0",
            "social_stgcnn.official",
            "social_stgcnn.seed1",
            *extra,
        ]
    # the temperature protocol decides a spread-matched result; the sampler a QMC one
    other = paper_jobs.Job(spread.name, "eth_ucy", spread.spec, 0, spread.folder, (1.0, 2.0), "fde")
    assert paper_jobs.job_key(spread, {}, {}) != paper_jobs.job_key(other, {}, {})
    default = next(j for j in plan.jobs if j.where == "eth_ucy" and j.name == qmc.name)
    assert paper_jobs.job_key(qmc, {}, {}) != paper_jobs.job_key(default, {}, {})


def test_recompute_writes_spread_matched_and_qmc_results_and_renders_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _data(data)
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
            "--only", "results,tables,readme", "--protocols", "eth_ucy", "--rows",
            "constant_velocity_sampled,spread_matched/constant_velocity_sampled",
            "--rows", "qmc/constant_velocity_sampled", "--metrics", "ade,fde",
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    assert "3 run, 0 already current, 0 failed" in capsys.readouterr().out
    results = reports / "results"
    spread = EvalResult.load(results / "spread_matched" / "constant_velocity_sampled.json")
    t = spread.config["temperature"]
    assert t["selected_on"] == "val" and t["option"] == "heading_scale"
    assert set(t["chosen"]) == set(SCENES)
    assert all(v in t["searched"][s] and set(t["grid"]) <= set(t["searched"][s])
               for s, v in t["chosen"].items())  # fmt: skip
    assert spread.scene("eth").extra["temperature"]["temperature"] == t["chosen"]["eth"]
    # its provenance names the val files it chose on, beside the test files it scored
    assert any("/val/" in k for k in spread.provenance["data_sha256"])
    qmc = EvalResult.load(results / "qmc" / "constant_velocity_sampled.json")
    assert qmc.config["sampler"] == "qmc" and "temperature" not in qmc.config
    assert main(args) == 0
    assert "0 run, 3 already current" in capsys.readouterr().out
    table = (reports / "tables" / "sampling.md").read_text("utf-8")
    assert "| Constant velocity, sampled heading (25 deg) | default " in table
    assert "temperature (val)" in table and "on the validation split only" in table
    readme = (reports / "README.md").read_text("utf-8")
    assert "## Default, spread-matched and QMC sampling" in readme
    assert "Spread-matched and QMC results" in (reports / "provenance.md").read_text("utf-8")
    records = json.loads((reports / "tables" / "sampling.json").read_text("utf-8"))["records"]
    chosen = {r["column"]: r["value"] for r in records if r["metric"] == "temperature"}
    assert chosen == t["chosen"]
    # a file of one folder copied to the other is rejected, naming the file
    qmc_path = results / "qmc" / "constant_velocity_sampled.json"
    qmc_path.write_bytes((results / "spread_matched" / qmc_path.name).read_bytes())
    with pytest.raises(ResultError, match="qmc/constant_velocity_sampled.json: sampler"):
        paper.read_inputs(reports)
    torch.manual_seed(0)


def test_sampling_table_placeholder_without_results(tmp_path: Path) -> None:
    table = paper.sampling(paper.read_inputs(tmp_path))
    assert table.header == ("Status",) and "spread-matched" in table.notes[0]


def test_sampled_constant_velocity_has_a_heading_temperature() -> None:
    base = create_model("constant_velocity_sampled")
    hot = create_model("constant_velocity_sampled", heading_scale=2.0)
    assert base.temperature_option == "heading_scale"
    assert hot.heading_std == pytest.approx(2 * base.heading_std)
    assert base.meta.variant == {"heading_std_deg": 25.0}  # unchanged at t = 1
    assert create_model("constant_velocity").temperature_option is None
    with pytest.raises(ValueError, match="heading_scale must be > 0"):
        create_model("constant_velocity_sampled", heading_scale=0.0)
