"""Cost of every metric on a UNIV-sized synthetic scene (the largest ETH/UCY test scene).

The scene copies the real UNIV test split's profile (947 windows, 24,334 agents, at most
57 per window; ``TRAJBENCH_BENCH_WINDOWS`` scales it) with random-walk trajectories, so
the numbers need no data. Two predictors span the metric code paths: Social-STGCNN
(random weights: same cost as the official ones; single Gaussian) and the sampled
constant-velocity baseline (sample-only: KDE-HDR coverage). Each metric is timed alone
through ``evaluate_windows`` (K = 20, 1000 KDE samples); ``predict`` is the K-sample
prediction alone, included in every other row.

    pytest bench/bench_metrics.py --benchmark-enable    # pytest-benchmark
    python bench/bench_metrics.py [--json PATH]         # a table of seconds
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import pytest
import torch

from trajbench.datasets.window import Window
from trajbench.models.registry import create_model
from trajbench.protocols.evaluate import evaluate_windows
from trajbench.protocols.metric_registry import list_metrics

UNIV_WINDOWS, UNIV_AGENTS, UNIV_MAX = 947, 24_334, 57
FIVE_SCENE_AGENTS = 33_654  # eth 181, hotel 1053, univ 24334, zara1 2253, zara2 5833
MODELS = ("social_stgcnn", "constant_velocity_sampled")


def univ_like_scene(num_windows: int = UNIV_WINDOWS, seed: int = 0) -> list[Window]:
    """Random-walk windows whose agent counts follow UNIV's mean and maximum."""
    rng = np.random.default_rng(seed)
    mean = UNIV_AGENTS / UNIV_WINDOWS
    counts = np.clip(rng.gamma(4.0, mean / 4.0, size=num_windows).round(), 2, UNIV_MAX)
    counts[0] = UNIV_MAX
    windows = []
    for i, n in enumerate(counts.astype(int)):
        start = rng.uniform(0, 15, size=(1, n, 2))
        vel = rng.normal(0, 0.4, size=(1, n, 2))
        walk = rng.normal(0, 0.05, size=(20, n, 2)).cumsum(0)
        pos = start + vel * np.arange(20)[:, None, None] + walk
        windows.append(Window(torch.from_numpy(pos).float(), tuple(range(n)), source=f"b{i}"))
    return windows


def run_metric(model_name: str, windows: list[Window], metric: str | None) -> float:
    """Seconds of one evaluation with one metric (None: prediction only)."""
    return timed_metric(model_name, windows, metric)[0]


def timed_metric(model_name: str, windows: list[Window], metric: str | None) -> tuple[float, float]:
    """(wall, CPU) seconds of one evaluation with one metric (None: prediction only;
    "all": every registered metric in one evaluation, shared passes run once)."""
    model = create_model(model_name)
    metrics = list_metrics() if metric == "all" else [metric] if metric else []
    wall, cpu = time.perf_counter(), time.process_time()
    evaluate_windows(model, windows, metrics=metrics, k=20, seed=0)
    return time.perf_counter() - wall, time.process_time() - cpu


@pytest.fixture(scope="module")
def scene() -> list[Window]:
    return univ_like_scene(int(os.environ.get("TRAJBENCH_BENCH_WINDOWS", UNIV_WINDOWS)))


@pytest.fixture(autouse=True)
def _threads():
    """One torch thread unless TRAJBENCH_BENCH_THREADS says otherwise (as bench_train)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("TRAJBENCH_BENCH_THREADS", "1")))
    yield
    torch.set_num_threads(previous)


# the expensive metrics alone, and everything in one evaluation; the script times each
BENCHED = [None, "kde_nll", "amd", "ece", "collision", "apd", "all"]


@pytest.mark.benchmark
@pytest.mark.parametrize("model_name", MODELS)
@pytest.mark.parametrize("metric", BENCHED)
def test_metric_cost(benchmark, scene, model_name, metric):
    benchmark.group = f"metrics on UNIV-sized scene ({model_name})"
    benchmark.extra_info.update(
        {"windows": len(scene), "agents": sum(w.num_agents for w in scene), "k": 20}
    )
    benchmark.pedantic(
        run_metric, args=(model_name, scene, metric), rounds=1, iterations=1, warmup_rounds=0
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=UNIV_WINDOWS)
    parser.add_argument("--metrics", default="all")
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--json", default=None)
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = univ_like_scene(args.windows)
    agents = sum(w.num_agents for w in scene)
    names = list_metrics() if args.metrics == "all" else args.metrics.split(",")
    info = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_avg_at_start": os.getloadavg(),
        "windows": len(scene),
        "agents": agents,
        "k": 20,
        "seconds": {},
    }
    models = args.models.split(",")
    print(f"{len(scene)} windows, {agents} agents, torch threads {torch.get_num_threads()}")
    print("| metric | " + " | ".join(f"{m} wall s | {m} CPU s" for m in models) + " |")
    print("|---|" + "---|---|" * len(models))
    for name in [None, *names, "all"]:
        row = {m: timed_metric(m, scene, name) for m in models}
        label = name or "predict"
        info["seconds"][label] = {m: {"wall": w, "cpu": c} for m, (w, c) in row.items()}
        cells = " | ".join(f"{w:.1f} | {c:.1f}" for w, c in row.values())
        print(f"| {label} | {cells} |", flush=True)
    scale = FIVE_SCENE_AGENTS / agents
    for m in models:
        wall, cpu = (info["seconds"]["all"][m][k] for k in ("wall", "cpu"))
        print(
            f"{m}: all metrics in one evaluation {wall:.0f} s wall, {cpu:.0f} s CPU; "
            f"five scenes (x{scale:.2f} agents) ~ {wall * scale:.0f} s wall"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
