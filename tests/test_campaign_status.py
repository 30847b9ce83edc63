"""``campaign status``'s time recorded so far and its count of the evaluations left, on
small synthetic run folders and a one-scene data root."""

from __future__ import annotations

import json
from pathlib import Path

from synthetic_root import synthetic_root
from test_spec_wiring import TINY

from trajbench.cli.cli import main
from trajbench.datasets import PIPELINE_VERSION
from trajbench.paper.job_states import kind
from trajbench.train.campaign import Run


def _run(reports: Path, run: Run, done: int, times: list[float], pipeline: int = PIPELINE_VERSION,
         diverged: bool = False, cpu: list[float | None] | None = None) -> None:  # fmt: skip
    """A run folder: last/meta.json after ``done`` of 250 epochs, and its history (with
    ``cpu`` the epochs' cpu_s, None: an epoch from before cpu_s)."""
    d = run.dir(reports)
    (d / "last").mkdir(parents=True)
    meta = {"epochs_done": done, "config": {"epochs": 250, "packing": "packed"},
            "provenance": {"data_pipeline": pipeline}}  # fmt: skip
    (d / "last" / "meta.json").write_text(json.dumps(meta))
    cpu = cpu or [None] * len(times)
    records = [{"epoch": i, "time_s": t} | ({} if c is None else {"cpu_s": c})
               for i, (t, c) in enumerate(zip(times, cpu, strict=True))]  # fmt: skip
    lines = [json.dumps(r) for r in records]
    (d / "history.jsonl").write_text("\n".join(lines) + "\n")
    if diverged:
        (d / "diverged.json").write_text("{}")


def test_the_time_recorded_sums_the_epoch_times_of_the_runs_trained(tmp_path: Path, capsys):
    model = "social_stgcnn"
    done, partial, diverged, stale, new = (Run(model, s, 0) for s in
                                           ("eth", "hotel", "univ", "zara1", "zara2"))  # fmt: skip
    _run(tmp_path, done, 250, [60.0] * 250)  # 15,000 s
    _run(tmp_path, partial, 100, [30.0] * 100)  # 3,000 s
    _run(tmp_path, diverged, 5, [120.0] * 5, diverged=True)  # 600 s
    _run(tmp_path, stale, 250, [1000.0] * 250, pipeline=PIPELINE_VERSION - 1)  # trains again
    args = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "1", "--models", model]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "1 diverged, 1 done, 1 new, 1 partial, 1 stale" in out
    # (15,000 + 3,000 + 600) s = 5.2 h, of the three runs with epochs; the stale run's not
    assert (
        "time recorded: 5.2 h of training (wall: the sum of the epoch times, time_s, in the "
        "history.jsonl of 3 run(s)); CPU: none recorded for training (its 355 epoch(s) "
        "predate cpu_s and recorded wall only); 1 stale run(s) not counted"
    ) in out
    assert new.dir(tmp_path).exists() is False
    # no paper.toml in the folder: the evaluations are not counted, and it says why
    assert f"evaluation: not planned: no spec {tmp_path / 'paper.toml'}" in out
    assert "nothing left" not in out


def test_the_cpu_time_recorded_sums_cpu_s_where_epochs_record_it(tmp_path: Path, capsys):
    """Runs resumed across issue 22 hold epochs with and without cpu_s: the CPU sum is of
    the epochs that record it, and the line says how many did not (nothing estimated)."""
    model = "social_stgcnn"
    new, resumed, old, stale = (Run(model, s, 0) for s in ("eth", "hotel", "univ", "zara1"))
    _run(tmp_path, new, 250, [60.0] * 250, cpu=[40.0] * 250)  # 10,000 s of CPU
    _run(tmp_path, resumed, 100, [30.0] * 100, cpu=[None] * 60 + [20.0] * 40)  # 800 s
    _run(tmp_path, old, 5, [120.0] * 5, diverged=True)  # wall only
    _run(tmp_path, stale, 250, [1.0] * 250, pipeline=PIPELINE_VERSION - 1, cpu=[1.0] * 250)
    args = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "1", "--models", model]
    assert main(args) == 0
    out = capsys.readouterr().out
    # wall (15,000 + 3,000 + 600) s = 5.2 h; CPU (10,000 + 800) s = 3.0 h
    assert (
        "time recorded: 5.2 h of training (wall: the sum of the epoch times, time_s, in the "
        "history.jsonl of 3 run(s)); CPU: 3.0 h of training (the sum of cpu_s over the 290 "
        "epoch(s) of 2 run(s) that record it; 65 older epoch(s) of 2 run(s) recorded wall "
        "only and are not in it); 1 stale run(s) not counted (they train again)"
    ) in out


SPEC = TINY  # a trainable row and a baseline, one scene


def test_status_counts_the_evaluations_left_until_nothing_is(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data = synthetic_root(tmp_path / "data", scenes=("eth",))
    spec = tmp_path / "tiny.toml"
    spec.write_text(SPEC)
    reports = tmp_path / "reports"
    common = ["--spec", str(spec), "--reports", str(reports), "--data-root", str(data)]
    status = ["campaign", "status", *common]
    recompute = ["paper", *common, "--recompute", "--only", "results", "--no-progress"]

    def shown() -> str:
        assert main(status) == 0
        return capsys.readouterr().out

    # the row's one run is to train: its jobs are not planned yet, the baseline's are
    out = shown()
    assert f"evaluation of {spec}: 2 to run (trajbench paper --recompute); the runs left" in out
    assert "nothing left" not in out
    # a diverged run is not evaluated: nothing left to train, two jobs left to evaluate
    _run(reports, Run("social_stgcnn", "eth", 0, folder="tiny"), 5, [1.0] * 5, diverged=True)
    out = shown()
    assert f"evaluation of {spec}: 2 to run (trajbench paper --recompute)\n" in out
    assert out.endswith("nothing left to train or refit\n")
    # one result with every metric: both default jobs (cv, cv.amd) are cut from it
    assert main([*recompute, "--metrics", "all"]) == 0
    capsys.readouterr()
    assert f"evaluation of {spec}: 2 to cut (trajbench paper --recompute)\n" in shown()
    assert main(recompute) == 0
    capsys.readouterr()
    out = shown()
    assert f"evaluation of {spec}: 2 current\n" in out
    assert out.endswith("nothing left to train or evaluate\n")
    assert "nothing left to train or refit" not in out


def test_a_states_kind_drops_its_detail():
    assert kind("to cut from x.json") == "to cut"
    assert kind("cannot run: no file y") == "cannot run"
    assert [kind(s) for s in ("current", "to run")] == ["current", "to run"]
    assert kind("to running") == "to running"  # only a whole word names a kind
