"""The campaign's grid, run states and status report, on fake run folders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trajbench.bench import campaign
from trajbench.bench.campaign import Run, epochs, paper_grid, status
from trajbench.bench.cli import main
from trajbench.bench.runlock import run_lock


def _state(reports: Path, run: Run, done: int, planned: int = 250) -> None:
    last = run.dir(reports) / "last"
    last.mkdir(parents=True)
    meta = {"epochs_done": done, "config": {"epochs": planned}}
    (last / "meta.json").write_text(json.dumps(meta))


def test_grid_is_the_papers_and_seed_major() -> None:
    grid = paper_grid(3)
    assert len(grid) == 3 * (3 * 5 + 2) == 51 and len(set(grid)) == 51
    assert grid[:3] == [Run(m, "eth", 0) for m in campaign.FULL]  # the ETH comparison first
    assert {r.seed for r in grid[:17]} == {0}
    assert {(r.model, r.scene) for r in grid if r.model.endswith(("z10", "z30"))} == {
        ("cvae_stgcnn.z10", "eth"),
        ("cvae_stgcnn.z30", "eth"),
    }


def test_states_follow_the_run_folder(tmp_path: Path, capsys) -> None:
    scenes = ("eth", "hotel", "univ", "zara1")
    new, partial, done, live = (Run("social_stgcnn", s, 0) for s in scenes)
    _state(tmp_path, partial, 3)
    _state(tmp_path, done, 250)
    _state(tmp_path, live, 7)
    with run_lock(live.dir(tmp_path)):  # a live process holds it
        assert [status(r, tmp_path) for r in (new, partial, done, live)] == [
            "new",
            "partial",
            "done",
            "running",
        ]
        args = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "1"]
        assert main([*args, "--models", "social_stgcnn"]) == 0
    assert epochs(new, tmp_path) is None and epochs(partial, tmp_path) == (3, 250)
    (partial.dir(tmp_path) / "campaign.pid").write_text("not a pid")
    assert status(partial, tmp_path) == "partial"
    out = capsys.readouterr().out
    assert "| social_stgcnn | hotel   |      0 | partial  | 3/250    | ?      |" in out
    assert "1 done, 2 new, 1 partial, 1 running" in out
    assert "4 run(s) have no epoch times to estimate from" in out  # no history.jsonl yet


def _history(reports: Path, run: Run, times: list[float]) -> None:
    run.dir(reports).mkdir(parents=True, exist_ok=True)
    lines = [json.dumps({"epoch": i, "time_s": t}) for i, t in enumerate(times)]
    (run.dir(reports) / "history.jsonl").write_text("\n".join(lines) + '\n{"epoch": 9, "ti')


def test_time_left_reads_the_epoch_times(tmp_path: Path, capsys) -> None:
    partial, done = Run("cvae_stgcnn.z20", "eth", 0), Run("cvae_stgcnn.z20", "eth", 1)
    same_model, other = Run("cvae_stgcnn.z20", "hotel", 0), Run("social_stgcnn", "eth", 0)
    _state(tmp_path, partial, 240)
    _history(tmp_path, partial, [100.0] * 25 + [6.0] * 19 + [7.0])  # own last 20: median 6
    _state(tmp_path, done, 250)
    _history(tmp_path, done, [6.0] * 250)
    left = campaign.time_left([partial, done, same_model, other], tmp_path)
    assert left[partial] == 10 * 6.0 and left[done] == 0.0
    # a new run borrows the model's epoch times (no run of hotel has any): the pooled median
    assert left[same_model] == 250 * 6.0 and left[other] is None
    args = ["campaign", "status", "--reports", str(tmp_path), "--seeds", "2", "--jobs", "2"]
    assert main([*args, "--models", "cvae_stgcnn.z20", "--scenes", "eth"]) == 0
    out = capsys.readouterr().out
    assert "| cvae_stgcnn.z20 | eth     |      0 | partial  | 240/250  | 1 min  |" in out
    assert "training left: about 1 min of one core, 0 min at --jobs 2" in out


def test_a_run_another_campaign_took_meanwhile_is_not_started_twice(tmp_path: Path, monkeypatch):
    import sys

    eth, hotel = Run("social_stgcnn", "eth", 0), Run("social_stgcnn", "hotel", 0)
    hotel_lock = hotel.dir(tmp_path) / "run.lock"
    hotel_lock.parent.mkdir(parents=True)
    # eth's stand-in command plays the other campaign: it starts "training" hotel (a
    # process that holds hotel's run lock for 2 s)
    holder = (
        "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT); "
        "fcntl.flock(fd, fcntl.LOCK_EX); print(1, flush=True); time.sleep(2)"
    )
    other = (
        "import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', sys.argv[2], "
        "sys.argv[1]], stdout=subprocess.PIPE); p.stdout.readline()"
    )
    started = []

    def fake_command(run, reports, data_root, resume):
        started.append(run)
        return [sys.executable, "-c", other, str(hotel_lock), holder]

    monkeypatch.setattr(campaign, "command", fake_command)
    pause = campaign.time.sleep
    monkeypatch.setattr(campaign.time, "sleep", lambda s: pause(min(s, 0.2)))
    finished = campaign.run_campaign([eth, hotel], tmp_path, jobs=1)
    assert started == [eth] and finished == [(eth, 0)]


def test_filters_pick_single_cells_and_name_unknown_values(tmp_path: Path, capsys) -> None:
    base = ["campaign", "status", "--reports", str(tmp_path)]
    assert main([*base, "--models", "cvae_stgcnn.z20", "--scenes", "hotel", "--seed", "2"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if "| cvae_stgcnn" in ln]
    assert rows == ["| cvae_stgcnn.z20 | hotel   |      2 | new      |          | ?      |"]
    with pytest.raises(SystemExit, match="--scenes: unknown mars; expected eth"):
        main([*base, "--scenes", "hotel,mars"])
