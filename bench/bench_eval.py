"""The whole 5-scene, K=20 Social-STGCNN evaluation: batched path vs a per-window loop.

Both include data loading (from the window cache) and graph building, and run in the same
session on the same machine. ``test_eval_process`` times the whole ``trajbench eval``
process, imports included.
"""

import os
import subprocess
import sys

from trajbench.bench.run_eval import EvalSpec, run_eval
from trajbench.datasets.scenes import SCENES, load_split


def _eval(data_root, batch_size: int) -> float:
    windows = {s: load_split(data_root, s, "test") for s in SCENES}
    spec = EvalSpec(model="social_stgcnn", weights="official", batch_size=batch_size)
    result = run_eval(spec, data_root, windows_by_scene=windows)
    return result.scene("eth").metrics["ade"]


def test_eval_batched(benchmark, data_root):
    _eval(data_root, 256)  # warm the window cache
    ade = benchmark.pedantic(_eval, args=(data_root, 256), rounds=5, warmup_rounds=1)
    assert 0.6 < ade < 0.9


def test_eval_per_window_loop(benchmark, data_root):
    ade = benchmark.pedantic(_eval, args=(data_root, 1), rounds=2, warmup_rounds=0)
    assert 0.6 < ade < 0.9


def test_eval_process(benchmark, data_root):
    cmd = [
        sys.executable,
        "-m",
        "trajbench.cli.cli",
        "eval",
        "--model",
        "social_stgcnn",
        "--weights",
        "official",
        "--no-progress",
        "--data-root",
        str(data_root),
    ]
    env = dict(os.environ)
    benchmark.pedantic(
        lambda: subprocess.run(cmd, check=True, capture_output=True, env=env),
        rounds=3,
        warmup_rounds=1,
    )
