"""Issue 16 item 1: one process per run directory, stale locks detected by the kernel."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_train import small_config, synthetic_data

from trajbench.cli.cli import main
from trajbench.train import campaign
from trajbench.train.train import train

# a stand-in for a second `trajbench train` holding the run: flock on run.lock, then sleep
HOLDER = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
time.sleep(60)
"""


def _hold(run_dir: Path) -> subprocess.Popen:
    run_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run_dir / "run.lock")], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_into_a_held_directory_is_refused_and_writes_nothing(tmp_path: Path):
    out = tmp_path / "run"
    holder = _hold(out)
    try:
        with pytest.raises(RuntimeError, match="in use by another running process"):
            train(small_config(out, epochs=1), data=synthetic_data(), progress=False)
        assert not (out / "config.toml").exists() and not (out / "last").exists()
        assert campaign.running(campaign.Run("x", "eth", 0), tmp_path) is False  # other dir
    finally:
        holder.kill()
        holder.wait()
    # the holder died without cleaning up: its lock is gone with it, the run proceeds
    run_dir = train(small_config(out, epochs=1), data=synthetic_data(), progress=False)
    assert (run_dir / "best" / "weights.pt").is_file()


def test_the_train_command_says_so_in_one_line(tmp_path: Path, capsys):
    out = tmp_path / "run"
    holder = _hold(out)
    try:
        rc = main(["train", "--model", "constant_velocity", "--scene", "eth", "--out", str(out)])
    finally:
        holder.kill()
        holder.wait()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "in use by another running process" in err[0]


def test_campaign_running_asks_the_lock_not_a_reused_pid(tmp_path: Path):
    run = campaign.Run("social_stgcnn", "eth", 0)
    d = run.dir(tmp_path)
    d.mkdir(parents=True)
    (d / "campaign.pid").write_text("1")  # pid 1 is always alive: a reused pid
    assert campaign.running(run, tmp_path) is False
    holder = _hold(d)
    try:
        assert campaign.running(run, tmp_path) is True
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.05)
    assert campaign.running(run, tmp_path) is False


def test_readers_share_a_run_and_keep_its_writer_out(tmp_path: Path):
    from trajbench.train.runlock import RunLocked, is_locked, run_lock

    run = tmp_path / "run"
    with run_lock(run, shared=True), run_lock(run, shared=True):
        assert not is_locked(run)  # read, not written: not "running"
        with pytest.raises(RunLocked, match="in use by another running process"):
            with run_lock(run):
                pass
    with run_lock(run):
        assert is_locked(run)
        with pytest.raises(RunLocked, match="being written by another running process"):
            with run_lock(run, shared=True):
                pass
