"""The campaign on Ray, end to end: a local 2-CPU Ray instance trains a tiny grid
(2 models x 2 scenes x 1 seed x 2 epochs on synthetic scenes) with one worker killed
mid-run, and every run ends bitwise equal to the local executor's command run here.

The worker is killed from inside its own run (a ``sitecustomize`` on the workers'
path, armed per test by a small JSON file): right after the run commits epoch 0, the
trainer SIGKILLs its parent, the Ray worker, which takes the trainer with it. No
timing race, so the test cannot miss the moment.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from trajbench.cli.cli import main
from trajbench.models.checkpoint import load_meta
from trajbench.train.campaign import Run, command, differing_weights, train_flags
from trajbench.train.campaign_state import load_state
from trajbench.train.runlock import is_locked
from trajbench.train.train import STATE_FILE

ray = pytest.importorskip("ray", reason="the Ray extra is not installed (pip install -e '.[ray]')")
pytestmark = pytest.mark.ray

MODELS, SCENES, EPOCHS = ("social_stgcnn", "cvae_stgcnn.z20"), ("eth", "hotel"), 2
GRID = [Run(m, s, 0) for m in MODELS for s in SCENES]
KILLED = Run("social_stgcnn", "eth", 0)

HOOK = """
import json, os, sys
_config = os.environ.get("TB_TEST_KILL_CONFIG")
_argv = getattr(sys, "orig_argv", [])
if _config and os.path.isfile(_config) and "trajbench.cli.cli" in _argv and "train" in _argv:
    _cfg = json.load(open(_config))
    _cell = [_argv[_argv.index(f) + 1] for f in ("--model", "--scene", "--seed") if f in _argv]
    if _cell == _cfg["run"]:
        import signal, time
        _replace = os.replace

        def _kill_worker_after_first_commit(src, dst):
            _replace(src, dst)
            if not str(dst).endswith(os.path.join("last", "state.pt")):
                return
            try:
                fd = os.open(_cfg["marker"], os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return  # killed once already: this is the resumed run
            deadline = time.monotonic() + 60
            while not os.path.exists(_cfg["wait_for"]) and time.monotonic() < deadline:
                time.sleep(0.05)  # ship mode: until the driver holds the epoch
            os.write(fd, str(os.getppid()).encode())
            os.close(fd)
            os.kill(os.getppid(), signal.SIGKILL)  # the Ray worker running this run
            time.sleep(60)  # its parent-death signal ends this process

        os.replace = _kill_worker_after_first_commit
"""


def _write_scene(root: Path, scene: str, split: str, seed: int) -> None:
    """An ETH/UCY-format file: 5 people walking 30 frames (frame step 10)."""
    g = torch.Generator().manual_seed(seed)
    lines = []
    for pid in range(5):
        start, vel = torch.rand(2, generator=g) * 8, torch.randn(2, generator=g) * 0.4
        for f in range(30):
            x, y = (start + vel * f + 0.05 * torch.randn(2, generator=g)).tolist()
            lines.append((f * 10, f"{f * 10}\t{pid + 1}\t{x:.4f}\t{y:.4f}"))
    folder = root / "eth_ucy" / scene / split
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "synthetic.txt").write_text("\n".join(t for _, t in sorted(lines)) + "\n")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One local Ray instance (2 CPUs) for the module; its workers carry the kill hook."""
    root = tmp_path_factory.mktemp("ray_campaign")
    data = root / "data"
    for i, scene in enumerate(SCENES):
        _write_scene(data, scene, "train", 2 * i)
        _write_scene(data, scene, "val", 2 * i + 1)
    hook = root / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    saved = dict(os.environ)
    # the raylet and its workers take the environment of ray.init; this process keeps its own
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(hook), saved.get("PYTHONPATH")]))
    os.environ["TB_TEST_KILL_CONFIG"] = str(root / "kill.json")
    os.environ["TRAJBENCH_CACHE"] = str(root / "cache")
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["RAY_memory_monitor_refresh_ms"] = "0"  # as the CLI's local instance
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    yield SimpleNamespace(root=root, data=data)
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(cluster) -> Path:
    """The grid never killed: each run's ``trajbench train`` command line as the local
    executor builds it, run in this process (the same code, without 4 interpreter starts)."""
    reports = cluster.root / "local"
    for run in GRID:
        argv = command(run, reports, str(cluster.data), False, train_flags(EPOCHS))
        assert argv[1:4] == ["-m", "trajbench.cli.cli", "train"]
        assert main(argv[3:]) == 0
    return reports


def _arm_kill(cluster, reports: Path) -> Path:
    marker = cluster.root / f"killed-{reports.name}"
    wait_for = KILLED.dir(reports) / "last" / STATE_FILE
    cfg = {"run": [KILLED.model, KILLED.scene, str(KILLED.seed)], "wait_for": str(wait_for)}
    (cluster.root / "kill.json").write_text(json.dumps({**cfg, "marker": str(marker)}))
    return marker


def _assert_same_weights(a: Path, b: Path) -> None:
    assert differing_weights(a, b) == [], f"{a} differs from {b}"


def _assert_resumed_on_a_worker(run_dir: Path) -> None:
    assert "resumed after epoch 0" in (run_dir / "train.log").read_text()
    prov = load_meta(run_dir / "last")["provenance"]
    (before,) = prov["earlier_segments"]  # the killed worker's epoch 0, then the resume's
    assert before["until_epoch"] == 0
    for seg in (before, prov):
        assert seg["worker"]["hostname"] and len(seg["worker"]["node"]) >= 16  # a Ray node id


def test_tiny_grid_survives_a_killed_worker_bitwise(cluster, reference, capsys):
    from trajbench.train.campaign_ray import run_campaign_ray

    reports = cluster.root / "ray"
    marker = _arm_kill(cluster, reports)
    finished = run_campaign_ray(
        GRID, reports, data_root=str(cluster.data), epochs=EPOCHS, retries=1, poll_s=0.2
    )
    assert {r: rc for r, rc in finished} == {r: 0 for r in GRID}
    assert marker.is_file(), "the worker was never killed"
    _assert_resumed_on_a_worker(KILLED.dir(reports))
    capsys.readouterr()
    cells = ["--seeds", "1", "--models", ",".join(MODELS), "--scenes", ",".join(SCENES)]
    assert (
        main(
            ["campaign", "compare", "--reports", str(reports), "--against", str(reference), *cells]
        )
        == 0
    )
    assert "4 runs done in both, 0 with different weights" in capsys.readouterr().out
    doc = load_state(reports)
    assert doc["finished"] and {v["state"] for v in doc["runs"].values()} == {"done"}
    assert doc["runs"]["social_stgcnn/eth/seed0"]["attempts"] == 2
    assert main(["campaign", "status", "--reports", str(reports), "--epochs", "2", *cells]) == 0
    out = capsys.readouterr().out
    assert "4 done" in out and "ray campaign ended" in out


def test_without_a_shared_folder_results_are_shipped_back(cluster, reference):
    """Each attempt trains in a scratch folder on its worker; the driver's copy, written
    epoch by epoch, is what the retry resumes from after the kill."""
    from trajbench.train.campaign_ray import run_campaign_ray

    reports = cluster.root / "ray-ship"
    marker = _arm_kill(cluster, reports)
    finished = run_campaign_ray(
        [KILLED], reports, data_root=str(cluster.data), epochs=EPOCHS, retries=1,
        results="ship", poll_s=0.2,
    )  # fmt: skip
    assert finished == [(KILLED, 0)] and marker.is_file()
    run_dir = KILLED.dir(reports)
    _assert_resumed_on_a_worker(run_dir)
    _assert_same_weights(run_dir, KILLED.dir(reference))
    assert not (run_dir / "campaign.pid").exists()  # claims are run locks, not pid files
    assert not is_locked(run_dir)  # the driver's claim is released
    assert "best: epoch" in (run_dir / "stdout.log").read_text()
    assert not list(run_dir.rglob(".*.tmp"))
