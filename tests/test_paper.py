"""``trajbench paper``: the committed tables regenerate, and the pipeline end to end.

``test_committed_tables_equal_a_regeneration`` renders the tables from the committed
``reports/results`` into a temporary folder and compares them with ``reports/tables``,
ignoring the timing columns of Table II (machine-dependent). The other tests build
tiny synthetic results, runs and data, so they need neither the real data nor a model.
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import pytest
import torch
from helpers import paper_spec

from trajbench.atomic import atomic_write_json
from trajbench.cli.cli import main
from trajbench.models.checkpoint import save_checkpoint
from trajbench.models.registry import create_model
from trajbench.paper import paper, paper_figures, paper_jobs
from trajbench.paper import plan as paper_plan
from trajbench.paper.inputs import _uneven_seeds_note
from trajbench.paper.runs import train_seed_of
from trajbench.paper.spec import load_spec
from trajbench.protocols.evaluate import EVAL_PROTOCOL_VERSION
from trajbench.protocols.results import EvalResult, SceneResult
from trajbench.reports.paper_numbers import SCENES


@pytest.fixture(autouse=True)
def _paper_spec(tmp_path: Path) -> None:
    paper_spec(tmp_path, tmp_path / "reports")  # the reports folders these tests make


REPORTS = Path(__file__).resolve().parents[1] / "reports"
TIMING_MARK = "Inference"


# ---------------------------------------------------------------------------- committed


def _drop_columns(cells: list[str], drop: list[int]) -> list[str]:
    return [c for i, c in enumerate(cells) if i not in drop]


def _without_timing(name: str, text: str) -> str:
    """Table II with its inference-time columns and machine notes removed."""
    if name.endswith(".json"):
        doc = json.loads(text)
        drop = [i for i, h in enumerate(doc["header"]) if TIMING_MARK in h]
        doc["header"] = _drop_columns(doc["header"], drop)
        doc["rows"] = [_drop_columns(r, drop) for r in doc["rows"]]
        doc["records"] = [r for r in doc["records"] if r["metric"] != "latency_ms"]
        doc["notes"] = [n for n in doc["notes"] if "timing" not in n and "Measured" not in n]
        return json.dumps(doc, indent=1)
    if name.endswith(".csv"):
        rows = list(csv.reader(io.StringIO(text)))
        return repr([r for r in rows if "latency_ms" not in r])
    sep = " & " if name.endswith(".tex") else "|"
    lines = text.splitlines()
    header = next(ln for ln in lines if TIMING_MARK in ln and sep in ln)
    drop = [i for i, c in enumerate(header.split(sep)) if TIMING_MARK in c]
    out = []
    for ln in lines:
        if "Measured columns" in ln or "timing" in ln or "\\caption" in ln:
            continue
        if ln.startswith("|:") or ln.startswith("|-"):
            continue  # md alignment row: widths follow the dropped cells
        out.append(sep.join(_drop_columns(ln.split(sep), drop)) if sep in ln else ln)
    return "\n".join(re.sub(r"\s+", " ", ln).strip() for ln in out)


def _committed_results() -> list[Path]:
    return sorted((REPORTS / "results").glob("*/*.json"))


def test_committed_tables_equal_a_regeneration(tmp_path: Path) -> None:
    if not _committed_results():
        pytest.skip("reports/results holds no results yet (run `trajbench paper --recompute`)")
    committed = REPORTS / "tables"
    assert committed.is_dir(), "reports/results exists but reports/tables does not: run paper"
    rc = main(["paper", "--reports", str(REPORTS), "--out", str(tmp_path), "--only", "tables"])
    assert rc == 0
    fresh = tmp_path / "tables"
    names = sorted(p.name for p in committed.iterdir() if p.is_file())
    assert names == sorted(p.name for p in fresh.iterdir()), "tables added or removed"
    stale = []
    for name in names:
        a, b = (committed / name).read_text("utf-8"), (fresh / name).read_text("utf-8")
        if name.startswith("table2_latent."):
            a, b = _without_timing(name, a), _without_timing(name, b)
        if a != b:
            stale.append(name)
    assert not stale, f"stale committed tables (rerun `trajbench paper`): {stale}"


def test_timing_mask_ignores_only_timing() -> None:
    header = "| Model | Params | Inference ms/step | ETH |"
    a = f"{header}\n|:--|--:|--:|--:|\n| x | 1 | 0.80 | 0.5 |\n"
    b = f"{header}\n|:--|--:|--:|--:|\n| x | 1 | 0.95 | 0.5 |\n"
    c = f"{header}\n|:--|--:|--:|--:|\n| x | 1 | 0.95 | 0.6 |\n"
    assert _without_timing("t.md", a) == _without_timing("t.md", b)
    assert _without_timing("t.md", b) != _without_timing("t.md", c)


# ---------------------------------------------------------------------------- fixture


def _prov() -> dict:
    return {
        "commit": "0" * 40,
        "dirty": False,
        "trajbench_version": "0.1.0",
        "data_pipeline": 2,
        "eval_protocol": EVAL_PROTOCOL_VERSION,
        "torch_version": "2.13.0+cpu",
        "machine": {"cpu": "Test CPU", "cpu_count": 2, "torch_threads": 2},
        "seeds": [0],
        "config": {},
        "data_sha256": {"eth_ucy/eth/test/a.txt": "a" * 64},
        "created": "2025-01-01T00:00:00+00:00",
    }


def _result(
    model: str,
    weights: str,
    base: float,
    *,
    train_seed: int | None = None,
    protocol: str = "eth_ucy",
    scenes: tuple[str, ...] = SCENES,
) -> EvalResult:
    out = []
    for i, s in enumerate(scenes):
        ade = round(base + 0.05 * i, 4)
        m = {"ade": ade, "fde": round(1.7 * ade, 4), "ade_joint": ade + 0.1,
             "fde_joint": round(1.7 * ade + 0.2, 4), "nll": 1.5 + i, "ece": 0.05,
             "miss_rate": 0.1}  # fmt: skip
        curve = {f"{p:g}": min(1.0, p * (0.8 + 0.05 * i)) for p in (0.1, 0.3, 0.5, 0.7, 0.9)}
        out.append(SceneResult(s, m, 50 + i, 120 + i, {}, {"calibration_curve": curve}))
    # the job name paper_jobs gives it: <model>.official, <model>.seed<k> or <model>
    name = model + (".official" if weights == "official" else "")
    name += f".seed{train_seed}" if train_seed is not None else ""
    cfg = {"paper_job": {"name": name, "train_seed": train_seed}}
    return EvalResult(model, weights, protocol, 20, [0], out, cfg, _prov())


def _latent(model: str, seed: int, units: int, scale: float, scene: str = "eth") -> dict:
    kl = [scale * (u % 5) / 5 for u in range(units)]
    diag = {"kl_per_unit": kl, "kl_total": sum(kl), "num_units": units, "active_units": 3,
            "active_units_conditional": 2, "prior_kl_to_standard": 4.0, "gap_ade": 0.2 * scale,
            "spread_ade": 0.3, "relative_gap_ade": 0.66}  # fmt: skip
    return {"config": {"model": model, "train_seed": seed, "scene": scene, "split": "val",
                       "num_samples": 20}, "diagnostics": diag, "provenance": _prov()}  # fmt: skip


def _write_fixture(reports: Path) -> None:
    eth = reports / "results" / "eth_ucy"
    spec = "reports/runs/cvae_stgcnn.z20/{scene}/seed%d/best"
    results = {
        "social_stgcnn.official": _result("social_stgcnn", "official", 0.45),
        "constant_velocity": _result("constant_velocity", "None", 0.55),
        "cvae_stgcnn.z20.seed0": _result("cvae_stgcnn.z20", spec % 0, 0.44, train_seed=0),
        "cvae_stgcnn.z20.seed1": _result("cvae_stgcnn.z20", spec % 1, 0.46, train_seed=1),
    }
    for name, r in results.items():
        r.save(eth / f"{name}.json")
    robot = _result("social_stgcnn", "official", 0.9, protocol="robot",
                    scenes=("S2-S4", "S2", "S3", "S4", "S1"))  # fmt: skip
    robot.save(reports / "results" / "robot" / "social_stgcnn.official.json")
    # paper reads only the results of finished runs: the runs behind the trained rows
    for seed in (0, 1):
        for scene in SCENES:
            _checkpoint(reports, "cvae_stgcnn.z20", scene, seed)
    _checkpoint(reports, "spp_cvae", "eth", 0)
    latent = reports / "results" / "latent"
    z20 = _latent("cvae_stgcnn.z20", 0, 100, 1)
    atomic_write_json(latent / "cvae_stgcnn.z20.seed0.eth.json", z20)
    atomic_write_json(latent / "spp_cvae.seed0.eth.json", _latent("spp_cvae", 0, 20, 1e-3))
    hotel = _latent("cvae_stgcnn.z20", 0, 100, 2, scene="hotel")
    atomic_write_json(latent / "cvae_stgcnn.z20.seed0.hotel.json", hotel)
    timing = {
        "device": "cpu",
        "machine": {"cpu": "Test CPU", "cpu_count": 2, "torch_threads": 2},
        "torch_version": "2.13.0+cpu",
        "torch_threads": 2,
        "models": {
            "social_stgcnn": {"params": 7563, "latency_s": {"mean": 1e-3, "std": 1e-4, "n": 10},
                              "latency_k20_s": {"mean": 2e-3, "std": 1e-4, "n": 5},
                              "throughput_windows_per_s": {"mean": 900.0, "std": 9.0, "n": 3},
                              "train_epoch_s": {"mean": 5.0, "std": 0.1, "n": 2}},
            "cvae_stgcnn.z20": {"params": 24472, "latency_s": {"mean": 2e-3, "std": 1e-4, "n": 10},
                                "latency_k20_s": {"mean": 5e-3, "std": 1e-4, "n": 5},
                                "throughput_windows_per_s": {"mean": 300.0, "std": 3.0, "n": 3},
                                "train_epoch_s": None},
        },
        "settings": {"latency_window": "ETH test", "throughput_split": "ETH val",
                     "train_split": "ETH train", "train_note": "synthetic"},
    }  # fmt: skip
    atomic_write_json(reports / "timing" / "timing.json", timing)


def _render(reports: Path, out: Path, *extra: str) -> None:
    args = ["paper", "--reports", str(reports), "--out", str(out)]
    assert main([*args, "--data-root", str(reports / "no-data"), *extra]) == 0


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*")
            if p.is_file() and p.suffix in (".md", ".tex", ".csv", ".json")}  # fmt: skip


# ---------------------------------------------------------------------------- end to end


def test_paper_pipeline_end_to_end(tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    _write_fixture(reports)
    (reports / "comparison.md").write_text("The CVAE lowers FDE here.\n", encoding="utf-8")
    _render(reports, reports)
    readme = (reports / "README.md").read_text("utf-8")
    sections = re.findall(r"^## (.+)$", readme, flags=re.M)
    assert sections[:2] == ["Table I: comparison with the paper", "Comparison with the paper"]
    table1 = readme.split("## Comparison")[0]
    assert "CVAE z_len=20 (reported)" in table1 and "CVAE z_len=20, trained (2 seeds)" in table1
    assert "| 0.45 ± 0.01 / 0.77 ± 0.02 |" in table1  # mean ± std of the two seeds on ETH
    assert "The CVAE lowers FDE here." in readme
    assert "[provenance.md](provenance.md)" in readme
    assert "no data" in readme or "data root" in readme  # the missing figures say why
    for key in paper.TABLE_ORDER:
        for ext in ("md", "tex", "csv", "json"):
            assert (reports / "tables" / f"{key}.{ext}").is_file(), (key, ext)
    t2 = (reports / "tables" / "table2_latent.md").read_text("utf-8")
    assert "1.00" in t2 and "2.00" in t2  # latencies from timing.json, in ms
    assert "encoder_summary" in (reports / "tables" / "table3_encoders.md").read_text("utf-8")
    assert "S4 (Pepper robot)" in (reports / "tables" / "robot.md").read_text("utf-8")
    # the ETH table keeps ETH; the per-scene table has both of z20's scenes, and no SPP
    eth_latent = (reports / "tables" / "latent_diagnostics.md").read_text("utf-8")
    assert " 40.00 |" in eth_latent and " 80.00 |" not in eth_latent  # kl_total: 40 vs 80
    scenes = (reports / "tables" / "latent_scenes.md").read_text("utf-8").splitlines()
    z20 = [line for line in scenes if line.startswith("| CVAE z_len=20")]
    assert [line.split("|")[2].strip() for line in z20] == ["ETH", "HOTEL"]
    assert " 80.00 |" in z20[1] and not any("SPP" in line for line in scenes)
    for stem in ("reliability", "latent_kl"):
        assert (reports / "figures" / f"{stem}.png").read_bytes().startswith(b"\x89PNG")
        assert (reports / "figures" / f"{stem}.pdf").is_file()
    assert (reports / "timing" / "timing.md").is_file()
    index = json.loads((reports / "figures" / "index.json").read_text())
    assert {e["stem"]: e["written"] for e in index}["qualitative"] is False

    # a second rendering elsewhere gives the same tables and README (figures are
    # test_reports' business); it reads the first one's figure index
    again = tmp_path / "again"
    (again / "figures").mkdir(parents=True)
    (again / "figures" / "index.json").write_bytes(
        (reports / "figures" / "index.json").read_bytes()
    )
    _render(reports, again, "--only", "tables,readme")
    inputs = ("results/", "runs/", "timing/timing.json", "comparison.md", "figures/")
    first = {k: v for k, v in _files(reports).items() if not k.startswith(inputs)}
    assert first == {k: v for k, v in _files(again).items() if not k.startswith(inputs)}


def test_empty_reports_render_with_notes(tmp_path: Path) -> None:
    _render(tmp_path, tmp_path, "--only", "tables,readme")
    readme = (tmp_path / "README.md").read_text("utf-8")
    assert readme.startswith("# trajbench reports")
    assert "No result of the official Social-STGCNN checkpoints yet." in readme
    robot = (tmp_path / "tables" / "robot.md").read_text("utf-8")
    assert "not generated" in robot


def _rows(*results: EvalResult) -> list:
    """``build_rows`` of results as the plan expects them: each by its job's row."""
    spec = load_spec(REPORTS / "paper.toml")
    rows = {r.name for r in spec.rows}
    pairs = []
    for r in results:
        name = r.config["paper_job"]["name"]
        row = name.rsplit(".seed", 1)[0] if ".seed" in name else name
        assert row in rows
        pairs.append((paper_jobs.Expected(r.model, train_seed_of(r), row=row), r))
    return paper.build_rows(pairs, spec)


def test_rows_group_training_seeds_in_spec_order() -> None:
    spec = "reports/runs/spp_cvae/{scene}/seed%d/best"
    rows = _rows(
        _result("constant_velocity", "None", 0.5),
        _result("spp_cvae", spec % 2, 0.5, train_seed=2),
        _result("social_stgcnn", "official", 0.5),
        _result("spp_cvae", spec % 0, 0.5, train_seed=0),
    )
    assert [(r.kind, r.name, len(r.results)) for r in rows] == [
        ("official", "social_stgcnn.official", 1),
        ("trained", "spp_cvae", 2),
        ("baseline", "constant_velocity", 1),
    ]
    assert rows[1].label == "SPP-CVAE (ablation), trained (2 seeds)"
    assert rows[1].train_seeds == [0, 2]


def test_uneven_seed_row_names_the_short_scenes() -> None:
    spec = "reports/runs/spp_cvae/{scene}/seed%d/best"
    (row,) = _rows(
        _result("spp_cvae", spec % 0, 0.5, scenes=("eth", "univ"), train_seed=0),
        _result("spp_cvae", spec % 1, 0.5, train_seed=1),
        _result("spp_cvae", spec % 2, 0.5, train_seed=2),
    )
    assert row.label == "SPP-CVAE (ablation), trained (2–3 seeds)"
    note = _uneven_seeds_note(row)
    short = "HOTEL seeds 1, 2; ZARA1 seeds 1, 2; ZARA2 seeds 1, 2"
    assert note.startswith(f"{row.label}: only {short} (")
    assert "ETH" not in note and "UNIV" not in note


# ---------------------------------------------------------------------------- recompute


def _checkpoint(reports: Path, model: str, scene: str, seed: int, done: bool = True) -> None:
    run = reports / "runs" / model / scene / f"seed{seed}"
    net = create_model(model)
    save_checkpoint(run / "best", net.state_dict(), {"model_config": {}})
    if not done:
        meta = {"epochs_done": 3, "config": {"epochs": 250}}
        atomic_write_json(run / "last" / "meta.json", meta)


def test_plan_follows_the_runs_layout(tmp_path: Path) -> None:
    _checkpoint(tmp_path, "cvae_stgcnn.z20", "eth", 0)
    _checkpoint(tmp_path, "cvae_stgcnn.z20", "hotel", 0)
    _checkpoint(tmp_path, "spp_cvae", "eth", 1, done=False)  # still training: left out
    plan = paper_plan.plan_jobs(tmp_path, tmp_path / "data", latent=True)
    names = [(j.protocol, j.name) for j in plan.jobs]
    assert ("eth_ucy", "cvae_stgcnn.z20.seed0") in names
    assert ("robot", "cvae_stgcnn.z20.seed0") not in names  # needs all five scenes
    assert not any("spp_cvae" in n for _, n in names)
    job = next(j for j in plan.jobs if j.name == "cvae_stgcnn.z20.seed0")
    assert list(job.spec.scenes) == ["eth", "hotel"]
    assert job.spec.weights.endswith("runs/cvae_stgcnn.z20/{scene}/seed0/best")
    assert [j.name for j in plan.latent] == [
        "cvae_stgcnn.z20.seed0.eth",
        "cvae_stgcnn.z20.seed0.hotel",
    ]
    assert plan.latent[1].path(tmp_path).name == "cvae_stgcnn.z20.seed0.hotel.json"
    one = paper_plan.plan_jobs(tmp_path, tmp_path / "data", rows=["*.hotel"], latent=True)
    assert [j.name for j in one.latent] == ["cvae_stgcnn.z20.seed0.hotel"]
    assert any("robot protocol skipped" in n for n in plan.notes)
    assert any("official Social-STGCNN checkpoints not found" in n for n in plan.notes)
    digests = paper_jobs.checkpoint_digests(job, tmp_path / "data")
    assert set(digests) == {"eth", "hotel"} and all(len(d) == 64 for d in digests.values())


def _synthetic_data(root: Path) -> None:
    """Five tiny scenes: three agents walking straight for 25 frames in each test split."""
    for i, scene in enumerate(("eth", "hotel", "univ", "zara1", "zara2")):
        lines = []
        for f in range(25):
            for agent in range(3):
                x, y = 0.4 * f + agent, 0.1 * f * (agent - 1) + i
                lines.append(f"{10 * f}\t{agent + 1}\t{x:.4f}\t{y:.4f}")
        folder = root / "eth_ucy" / scene / "test"
        folder.mkdir(parents=True)
        (folder / f"{scene}.txt").write_text("\n".join(lines) + "\n")


def test_recompute_writes_then_skips_current_results(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
            "--only", "results,tables,readme", "--protocols", "eth_ucy", "--rows",
            "constant_velocity*", "--metrics", "ade,fde,ece", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "2 run, 0 already current, 0 failed" in out
    path = reports / "results" / "eth_ucy" / "constant_velocity.json"
    result = EvalResult.load(path)
    assert [s.scene for s in result.scenes] == ["eth", "hotel", "univ", "zara1", "zara2"]
    assert result.scene("eth").metrics["ade"] == pytest.approx(0.0, abs=1e-4)  # straight lines
    assert "calibration_curve" in result.scene("eth").extra
    assert result.config["paper_job"]["name"] == "constant_velocity"
    assert result.provenance["job_time"]["cpu_s"] > 0  # each job's CPU time (issue 23)
    jobs_md = (reports / "timing" / "jobs.md").read_text("utf-8")
    assert "| eth_ucy/constant_velocity |" in jobs_md
    before = path.stat().st_mtime_ns
    assert main(args) == 0
    assert "0 run, 2 already current" in capsys.readouterr().out
    assert path.stat().st_mtime_ns == before
    table1 = (reports / "tables" / "table1_compare.md").read_text("utf-8")
    assert "| Constant velocity " in table1
    torch.manual_seed(0)  # leave global RNG state tidy for other tests


def _default_paired(plan: paper_jobs.Plan) -> list[paper_jobs.PairedJob]:
    """The plan's default-sampling paired jobs (paper.toml pairs each row under both)."""
    return [j for j in plan.paired if j.sampling == "default"]


def test_paired_jobs_pair_seeds_on_common_scenes_and_render(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    torch.manual_seed(0)
    for scene in ("eth", "hotel"):
        _checkpoint(reports, "cvae_stgcnn.z20", scene, 0)
    for scene in ("eth", "zara1"):
        _checkpoint(reports, "social_stgcnn", scene, 0)
    _checkpoint(reports, "social_stgcnn", "eth", 1)  # no CVAE of seed 1: no pair
    (job,) = _default_paired(paper_plan.plan_jobs(reports, data, latent=False))
    assert job.name == "cvae_stgcnn.z20_vs_social_stgcnn.seed0" and job.scenes == ("eth",)
    assert not paper_jobs.paired_is_current(job, reports)
    paper_jobs.run_paired_job(job, data, reports)
    assert paper_jobs.paired_is_current(job, reports)
    doc = json.loads(job.path(reports).read_text())
    assert [(r["scene"], r["metric"]) for r in doc["rows"]] == [("eth", "ade"), ("eth", "fde")]
    row = doc["rows"][0]
    assert row["diff"] == pytest.approx(row["a"] - row["b"]) and row["lo"] <= row["hi"]
    inputs = paper.read_inputs(reports)
    table = paper.paired(inputs)
    assert table.groups[0][0][:3] == ("CVAE z_len=20 - Social-STGCNN", "ETH", "0")
    provenance = paper.provenance_text(inputs).split("### Paired bootstrap")[1]
    assert "| cvae_stgcnn.z20 | social_stgcnn | 0 | eth | `" in provenance
    entry = paper_figures.paired_forest(inputs, reports)
    drawn = json.loads((reports / "figures" / "paired_bootstrap.json").read_text())
    assert entry.written and list(drawn) == [
        "ADE: CVAE z_len=20 - Social-STGCNN",
        "FDE: CVAE z_len=20 - Social-STGCNN",
    ]
    assert drawn["FDE: CVAE z_len=20 - Social-STGCNN"][0]["diff"] == pytest.approx(
        doc["rows"][1]["diff"]
    )
    _checkpoint(reports, "social_stgcnn", "eth", 0)  # new weights: the result is stale
    (job,) = _default_paired(paper_plan.plan_jobs(reports, data, latent=False))
    assert not paper_jobs.paired_is_current(job, reports)
    _checkpoint(reports, "spp_cvae", "zara1", 0)  # the SPP ablation gets its own pair
    jobs = _default_paired(paper_plan.plan_jobs(reports, data, latent=False))
    assert [(j.name, j.scenes) for j in jobs] == [
        ("cvae_stgcnn.z20_vs_social_stgcnn.seed0", ("eth",)),
        ("spp_cvae_vs_social_stgcnn.seed0", ("zara1",)),
    ]
    torch.manual_seed(0)


def test_a_failed_evaluation_is_recorded_for_the_report_and_cleared(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from trajbench.protocols.evaluate import NonFinitePredictionError

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
            "--only", "results,readme", "--protocols", "eth_ucy", "--rows",
            "constant_velocity", "--metrics", "ade,fde", "--no-progress"]  # fmt: skip
    real = paper_jobs.run_job

    def diverge(*a, **kw):
        raise NonFinitePredictionError("constant_velocity predicted non-finite positions")

    monkeypatch.setattr(paper_jobs, "run_job", diverge)
    assert main(args) == 1
    record = reports / "results" / "failed" / "eth_ucy.constant_velocity.json"
    assert json.loads(record.read_text())["error"].startswith("NonFinitePredictionError")
    assert not (reports / "results" / "eth_ucy" / "constant_velocity.json").exists()
    readme = (reports / "README.md").read_text("utf-8")
    assert "evaluation eth_ucy/constant_velocity failed: NonFinitePredictionError" in readme
    # the same job with the same inputs is refused as recorded, not run again
    calls = []
    monkeypatch.setattr(paper_jobs, "run_job", lambda *a, **kw: calls.append(a) or diverge())
    capsys.readouterr()
    assert main(args) == 0 and calls == []
    assert "1 refused as before" in capsys.readouterr().out
    dry = ["paper", "--reports", str(reports), "--data-root", str(data), "--dry-run",
           "--protocols", "eth_ucy", "--rows", "constant_velocity",
           "--metrics", "ade,fde"]  # fmt: skip
    assert main(dry) == 0
    out = capsys.readouterr().out
    assert "eth_ucy/constant_velocity: refused: NonFinitePredictionError" in out
    from trajbench.cli.campaign_status import Evaluation

    assert Evaluation(counts={"current": 3, "refused": 1}).left == 0
    monkeypatch.setattr(paper_jobs, "run_job", real)
    assert main([*args, "--retry-failed"]) == 0
    assert not record.exists()
    assert "failed" not in (reports / "README.md").read_text("utf-8")
    capsys.readouterr()


def test_a_recorded_failure_of_other_inputs_runs_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """A failure record made before the key was recorded, or with other checkpoints or
    data, does not refuse the job: it runs (and here succeeds)."""
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    record = reports / "results" / "failed" / "eth_ucy.constant_velocity.json"
    record.parent.mkdir(parents=True)
    for doc in (
        {"job": "constant_velocity", "protocol": "eth_ucy", "error": "E: old"},
        {"job": "constant_velocity", "protocol": "eth_ucy", "error": "E", "key": "x"},
    ):
        record.write_text(json.dumps(doc))
        args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
                "--only", "results", "--protocols", "eth_ucy", "--rows",
                "constant_velocity", "--metrics", "ade,fde", "--no-progress"]  # fmt: skip
        assert main(args) == 0 and not record.exists()
        (reports / "results" / "eth_ucy" / "constant_velocity.json").unlink()
    capsys.readouterr()


def test_a_job_whose_data_is_missing_fails_under_its_folder_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)  # ETH/UCY only: no SDD
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--recompute",
            "--only", "results", "--rows", "sdd/constant_velocity", "--metrics", "ade,fde",
            "--no-progress"]  # fmt: skip
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "failed sdd/constant_velocity: FileNotFoundError: missing split folder" in err


def test_rows_take_several_globs_separated_by_commas(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    args = ["paper", "--reports", str(reports), "--data-root", str(data), "--dry-run",
            "--protocols", "eth_ucy", "--rows", "constant_velocity,nothing*"]  # fmt: skip
    assert main(args) == 0
    jobs = [ln.split(":")[0] for ln in capsys.readouterr().out.splitlines() if ": to run" in ln]
    # not constant_velocity_sampled; the row's AMD/AMV job with it
    assert jobs == ["eth_ucy/constant_velocity", "eth_ucy/constant_velocity.amd"]


def test_a_glob_may_name_one_job_of_a_row_and_a_glob_naming_none_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    base = ["paper", "--reports", str(reports), "--data-root", str(data), "--dry-run",
            "--protocols", "eth_ucy"]  # fmt: skip
    assert main([*base, "--rows", "constant_velocity_sampled.prob*", "--rows", "!*.amd"]) == 0
    jobs = [ln.split(":")[0] for ln in capsys.readouterr().out.splitlines() if ": to run" in ln]
    assert jobs == ["eth_ucy/constant_velocity_sampled.prob"]  # not its row's other jobs
    assert main([*base, "--rows", "no_such_row*,!*.amd"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "--rows no_such_row*,!*.amd matches no job" in out.err


def test_a_result_of_every_metric_is_cut_into_the_split_jobs_unrun(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A result made with every metric in one job becomes the default plan's job and its
    ``.amd`` job without running either, and each cut equals the job run on its own: a
    metric's value does not depend on the metrics evaluated beside it."""
    from trajbench.paper.spec import parse_spec
    from trajbench.paper.spec_jobs import checked

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    doc = {"row": [{"name": "cvs", "model": "constant_velocity_sampled",
                    "tables": ["table1_compare", "probabilistic"]}]}  # fmt: skip
    spec = checked(parse_spec(doc))

    def plan(**kw):
        return paper_plan.plan_jobs(reports, data, spec=spec, protocols=("eth_ucy",),
                                    latent=False, sampling=False, **kw)  # fmt: skip

    whole = plan(metrics="all")
    assert [j.name for j in whole.jobs] == ["cvs"]
    paper_jobs.recompute(whole, reports, data, progress=False, log=lambda _: None)
    split = plan()
    assert [j.name for j in split.jobs] == ["cvs", "cvs.amd"]

    def must_not_run(*_a, **_k):
        raise AssertionError("a job ran that its stored result already answers")

    with monkeypatch.context() as m:
        m.setattr(paper_jobs, "run_job", must_not_run)
        summary = paper_jobs.recompute(split, reports, data, progress=False, log=lambda _: None)
    assert summary.ran == ["eth_ucy/cvs", "eth_ucy/cvs.amd"] and not summary.failed
    again = paper_jobs.recompute(split, reports, data, progress=False, log=lambda _: None)
    assert again.ran == [] and len(again.skipped) == 2
    for job in split.jobs:
        cut = EvalResult.load(job.path(reports))
        assert cut.provenance["subset_of"]["file"] == "cvs.json"
        digests = paper_jobs.checkpoint_digests(job, data)
        alone = paper_jobs.run_job(job, data, digests, lambda _: None)
        assert cut.config["metrics"] == alone.config["metrics"] == list(job.spec.metrics)
        assert cut.config["paper_job"] == alone.config["paper_job"]
        for a, b in zip(cut.scenes, alone.scenes, strict=True):
            assert a.metrics == b.metrics and a.extra.keys() == b.extra.keys()
    amd = EvalResult.load(split.jobs[1].path(reports)).scene("eth").metrics
    assert set(amd) == {"amd", "amv", "amd_degenerate"}
    torch.manual_seed(0)
