"""Training epochs on the ETH training split: packed, bucketed and one window per forward.

All loops run in one process, on the same machine, over the same shuffled window order,
with SGD steps of 128 windows, so every ratio compares numbers of the same run:

- ``packed``: ``Trainer.train_epoch`` with ``packing="packed"`` (the default since
  issue 15: a step's windows as rows, ``trajbench.models.packed``);
- ``bucket``: the same trainer with ``packing="bucket"`` (the trainer before issue 15:
  each step padded into a few forward passes by agent count);
- ``per_window``: the same model, one window per forward, the 128 losses summed and
  divided by 128 before one backward (upstream's ``train.py``), graphs prebuilt;
- ``per_window_upstream_module``: the same loop with upstream's own module layout
  (``tests/upstream_reference.py``: plain ``nn.BatchNorm2d``, no masks), graphs prebuilt:
  the baseline of the issue's 10x target;
- ``per_window_building_graphs``: ``per_window`` building each window's graph in the loop
  (``collate`` of one window), i.e. without any caching (``--all``).

The CVAE (z 20) section times ``packed`` against ``bucket`` the same way (the issue's 4x
target). One-off costs are reported beside: building every graph of the split batched
(``WindowStore``) and upstream-style (Python loops + networkx, timed on a sample of
windows and scaled to the split).

Threads default to 1: on the shared 2-core development machine two intra-op threads
made every loop slower (OpenMP threads spin-wait while other processes hold the cores);
``--threads 2`` measures that case. Wall and process CPU time are both reported, as
medians over the repeats; on a loaded machine the CPU time is the steadier of the two
(``loadavg_before``/``loadavg_after`` say how loaded it was).

The stacked section (``--stack 1,3,5,15``) times ``train.stack.StackTrainer`` epochs of R
runs (seeds 0..R-1, ETH) against solo packed epochs, taking turns, per run-epoch: CPU and
wall seconds of one stacked epoch divided by R (the CVAE with ``rng="keyed"``, whose draws
are one call per stacked step, and with the default per-window streams).

``python bench/bench_train.py [--threads N] [--json FILE]`` prints the numbers;
``measure_train_epoch()`` returns them; under pytest-benchmark (``tox -e bench``) each
loop is a benchmark.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from trajbench.bench.provenance import machine
from trajbench.datasets.batch import TrajBatch, collate
from trajbench.datasets.window import Window
from trajbench.models.base import BivariateGaussian
from trajbench.models.losses import bivariate_nll
from trajbench.train.config import TrainConfig
from trajbench.train.train import TrainData, Trainer, WindowStore, load_data

TESTS_DIR = Path(__file__).resolve().parents[1] / "tests"
BATCH = 128


def _default_root() -> Path:
    return Path(os.environ.get("TRAJBENCH_DATA", Path(__file__).parents[2] / "shared/data"))


def _trainer(data: TrainData, packing: str = "packed", model: str = "social_stgcnn") -> Trainer:
    cfg = TrainConfig(model=model, scene="eth", packing=packing)
    return Trainer(cfg, data, progress=False)


def _epochs(trainer: Trainer) -> Callable[[], Any]:
    """A callable training the next epoch (after one warm-up epoch)."""
    epoch = iter(range(10**6))
    trainer.train_epoch(next(epoch))
    return lambda: trainer.train_epoch(next(epoch))


def _interleaved(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, dict[str, Any]]:
    """Time each callable ``repeats`` times, taking turns, so that a change in the
    machine's load hits every loop alike."""
    runs: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            runs[name][0].append(time.perf_counter() - t)
            runs[name][1].append(time.process_time() - c)
    return {k: _summary(w, c) for k, (w, c) in runs.items()}


def _summary(wall: list[float], cpu: list[float]) -> dict[str, Any]:
    return {
        "median_s": statistics.median(wall),
        "min_s": min(wall),
        "cpu_median_s": statistics.median(cpu),
        "runs_s": wall,
        "cpu_runs_s": cpu,
    }


def _per_window_epoch(
    model: torch.nn.Module,
    batch_of: Callable[[int], TrajBatch],
    loss_of: Callable[[torch.nn.Module, TrajBatch], torch.Tensor],
    order: list[int],
) -> None:
    """Upstream's loop: one window per forward, sum over 128, one backward and step."""
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    for start in range(0, len(order), BATCH):
        step = order[start : start + BATCH]
        opt.zero_grad()
        total = sum(loss_of(model, batch_of(i)) for i in step)
        (total / len(step)).backward()
        opt.step()


def _ours_loss(model: torch.nn.Module, batch: TrajBatch) -> torch.Tensor:
    return model.training_loss(batch, epoch=0, generator=torch.Generator())[0]


def _upstream_loss(model: torch.nn.Module, batch: TrajBatch) -> torch.Tensor:
    v = batch.obs_rel.permute(0, 3, 1, 2)  # (1, 2, 8, V)
    raw = model(v, batch.obs_laplacian[0]).permute(0, 2, 3, 1)  # (1, 12, V, 5)
    g = BivariateGaussian.from_raw(raw.unsqueeze(0))
    return bivariate_nll(g, batch.fut_rel, batch.mask).mean()


def _upstream_graph_seconds(windows: list[Window], sample: int) -> float | None:
    """Seconds upstream's graph code (loops + networkx) needs per window, on a sample."""
    sys.path.insert(0, str(TESTS_DIR))
    try:
        from upstream_reference import ref_graph
    except ImportError:
        return None
    finally:
        sys.path.remove(str(TESTS_DIR))
    idx = torch.randperm(len(windows), generator=torch.Generator().manual_seed(0))[:sample]
    t = time.perf_counter()
    for i in idx.tolist():
        ref_graph(windows[i].rel.numpy())  # upstream builds graphs over all 20 frames
    return (time.perf_counter() - t) / len(idx)


def _timed(fn: Callable[[], Any], repeats: int) -> dict[str, Any]:
    """Wall and process CPU seconds per run: on a shared machine CPU time is the steadier."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return _summary(wall, cpu)


def _ratios(loops: dict[str, dict[str, Any]], base: str, key: str) -> dict[str, float]:
    return {k: v[key] / loops[base][key] for k, v in loops.items() if k != base}


def measure_train_epoch(
    data_root: str | Path | None = None,
    *,
    threads: int = 1,
    batched_epochs: int = 5,
    per_window_epochs: int = 1,
    cvae_epochs: int = 3,
    graph_sample: int = 100,
    everything: bool = False,
) -> dict[str, Any]:
    """Time the loops above on the ETH training split; returns seconds and provenance."""
    root = Path(data_root) if data_root is not None else _default_root()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        data = load_data(TrainConfig(scene="eth", data_root=str(root)))
        windows = data.train
        load_before = os.getloadavg()
        t = time.perf_counter()
        WindowStore(windows)
        store_s = time.perf_counter() - t

        results = _interleaved(
            {
                "packed": _epochs(_trainer(data, "packed")),
                "bucket": _epochs(_trainer(data, "bucket")),
            },
            batched_epochs,
        )
        order = torch.randperm(len(windows), generator=torch.Generator().manual_seed(0)).tolist()
        singles = [collate([w]) for w in windows]  # prebuilt graphs, as upstream's dataset
        sys.path.insert(0, str(TESTS_DIR))
        try:
            from upstream_reference import RefSocialSTGCNN

            torch.manual_seed(0)
            up = RefSocialSTGCNN()
            results["per_window_upstream_module"] = _timed(
                lambda: _per_window_epoch(up, singles.__getitem__, _upstream_loss, order),
                per_window_epochs,
            )
        except ImportError:
            pass
        finally:
            sys.path.remove(str(TESTS_DIR))
        torch.manual_seed(0)
        ours = _trainer(data).model
        results["per_window"] = _timed(
            lambda: _per_window_epoch(ours, singles.__getitem__, _ours_loss, order),
            per_window_epochs,
        )
        if everything:
            results["per_window_building_graphs"] = _timed(
                lambda: _per_window_epoch(ours, lambda i: collate([windows[i]]), _ours_loss, order),
                per_window_epochs,
            )
        cvae = {}
        if cvae_epochs:
            cvae = _interleaved(
                {p: _epochs(_trainer(data, p, "cvae_stgcnn.z20")) for p in ("packed", "bucket")},
                cvae_epochs,
            )
        per_graph = _upstream_graph_seconds(windows, graph_sample) if everything else None
        out = {
            "benchmark": "training epoch, ETH train split",
            "windows": len(windows),
            "agents": int(sum(w.num_agents for w in windows)),
            "steps": -(-len(windows) // BATCH),
            "threads": threads,
            "loops": results,
            "speedup_of_packed": _ratios(results, "packed", "median_s"),
            "cpu_speedup_of_packed": _ratios(results, "packed", "cpu_median_s"),
            "cvae_z20_loops": cvae,
            "cvae_z20_speedup_of_packed": _ratios(cvae, "packed", "median_s") if cvae else {},
            "cvae_z20_cpu_speedup_of_packed": (
                _ratios(cvae, "packed", "cpu_median_s") if cvae else {}
            ),
            "one_off": {
                "graphs_batched_s": store_s,
                "graphs_upstream_style_s": None if per_graph is None else per_graph * len(windows),
                "graphs_upstream_style_sample": graph_sample,
            },
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "machine": machine(),
            "torch": torch.__version__,
            "python": platform.python_version(),
        }
        return out
    finally:
        torch.set_num_threads(previous)


STACK_MODELS = (
    ("social_stgcnn", {}),
    ("cvae_stgcnn.z20", {"rng": "keyed"}),
    ("cvae_stgcnn.z20", {}),
)


def measure_stacked(
    data_root: str | Path | None = None,
    *,
    sizes: tuple[int, ...] = (1, 3, 5, 15),
    repeats: int = 2,
    threads: int = 1,
    models=STACK_MODELS,
) -> dict[str, Any]:
    """Seconds per run-epoch, solo packed vs stacked at each R, on the ETH train split."""
    from trajbench.train.stack import StackTrainer

    root = Path(data_root) if data_root is not None else _default_root()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        data = load_data(TrainConfig(scene="eth", data_root=str(root)))
        load_before = os.getloadavg()
        rows = []
        for model, kwargs in models:

            def cfg(seed: int, model=model, kwargs=kwargs) -> TrainConfig:
                return TrainConfig(model=model, scene="eth", seed=seed, model_kwargs=kwargs)

            solo = Trainer(cfg(0), data, progress=False)
            for r in sizes:
                stack = StackTrainer([Trainer(cfg(k), data, progress=False) for k in range(r)])
                runs = list(range(r))
                stack.train_epoch(runs)  # warm-up
                fns = {"solo": _epochs(solo), "stacked": lambda s=stack, n=runs: s.train_epoch(n)}
                timed = _interleaved(fns, repeats)
                rows.append({
                    "model": model,
                    "model_kwargs": kwargs,
                    "R": r,
                    "solo_cpu_s": timed["solo"]["cpu_median_s"],
                    "solo_wall_s": timed["solo"]["median_s"],
                    "stacked_cpu_per_run_s": timed["stacked"]["cpu_median_s"] / r,
                    "stacked_wall_per_run_s": timed["stacked"]["median_s"] / r,
                    "runs": timed,
                })  # fmt: skip
                print(_stack_line(rows[-1]), flush=True)
        return {
            "benchmark": "training epoch per run, solo vs stacked, ETH train split",
            "threads": threads,
            "rows": rows,
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "machine": machine(),
            "torch": torch.__version__,
        }
    finally:
        torch.set_num_threads(previous)


def _stack_line(row: dict[str, Any]) -> str:
    kw = ",".join(f"{k}={v}" for k, v in row["model_kwargs"].items())
    name = row["model"] + (f" ({kw})" if kw else "")
    return (
        f"  {name:32s} R={row['R']:3d}  solo cpu {row['solo_cpu_s']:7.3f} s wall "
        f"{row['solo_wall_s']:7.3f} s | stacked per run: cpu {row['stacked_cpu_per_run_s']:7.3f}"
        f" s wall {row['stacked_wall_per_run_s']:7.3f} s"
    )


# ---------------------------------------------------------------- pytest-benchmark


@pytest.fixture(autouse=True)
def _threads():
    """The script's default thread count (see the module docstring), restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("TRAJBENCH_BENCH_THREADS", "1")))
    yield
    torch.set_num_threads(previous)


def _bench_data(data_root: Path) -> TrainData:
    return load_data(TrainConfig(scene="eth", data_root=str(data_root)))


@pytest.mark.parametrize("r", [1, 3, 5, 15])
@pytest.mark.parametrize("model", ["social_stgcnn", "cvae_stgcnn.z20"])
def test_train_epoch_stacked(benchmark, data_root, model, r):
    """One stacked epoch of r runs (the per-run figure is the time divided by r)."""
    from trajbench.train.stack import StackTrainer

    data = _bench_data(data_root)
    kw = {"rng": "keyed"} if model != "social_stgcnn" else {}
    cfgs = [TrainConfig(model=model, scene="eth", seed=k, model_kwargs=kw) for k in range(r)]
    stack = StackTrainer([Trainer(c, data, progress=False) for c in cfgs])
    runs = list(range(r))
    benchmark.pedantic(lambda: stack.train_epoch(runs), rounds=2, warmup_rounds=1)


@pytest.mark.parametrize("packing", ["packed", "bucket"])
@pytest.mark.parametrize("model", ["social_stgcnn", "cvae_stgcnn.z20"])
def test_train_epoch(benchmark, data_root, model, packing):
    trainer = _trainer(_bench_data(data_root), packing, model)
    epoch = iter(range(10**6))
    benchmark.pedantic(lambda: trainer.train_epoch(next(epoch)), rounds=3, warmup_rounds=1)


def test_train_epoch_per_window(benchmark, data_root):
    data = _bench_data(data_root)
    singles = [collate([w]) for w in data.train]
    order = torch.randperm(len(singles), generator=torch.Generator().manual_seed(0)).tolist()
    model = _trainer(data).model
    benchmark.pedantic(
        lambda: _per_window_epoch(model, singles.__getitem__, _ours_loss, order),
        rounds=1,
        warmup_rounds=0,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads (see module doc)")
    p.add_argument("--batched-epochs", type=int, default=5)
    p.add_argument("--per-window-epochs", type=int, default=1)
    p.add_argument("--cvae-epochs", type=int, default=3, help="0 skips the CVAE section")
    p.add_argument("--all", action="store_true", help="also the uncached loop and graph build")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    p.add_argument(
        "--stack",
        default=None,
        metavar="R,R,...",
        help="instead: solo vs stacked epochs per run at these stack sizes (e.g. 1,3,5,15)",
    )
    p.add_argument("--stack-repeats", type=int, default=2)
    args = p.parse_args(argv)
    if args.stack:
        sizes = tuple(int(x) for x in args.stack.split(","))
        out = measure_stacked(
            args.data_root, sizes=sizes, repeats=args.stack_repeats, threads=args.threads
        )
        print(f"load before {out['loadavg_before']}, after {out['loadavg_after']}")
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(out, indent=2) + "\n")
        return 0
    out = measure_train_epoch(
        args.data_root,
        threads=args.threads,
        batched_epochs=args.batched_epochs,
        per_window_epochs=args.per_window_epochs,
        cvae_epochs=args.cvae_epochs,
        everything=args.all,
    )
    print(f"{out['benchmark']}: {out['windows']} windows, {out['steps']} steps, "
          f"{out['threads']} threads, load {out['loadavg_before'][0]:.1f}")  # fmt: skip
    sections = [("social_stgcnn", out["loops"], out["speedup_of_packed"],
                 out["cpu_speedup_of_packed"]),
                ("cvae_stgcnn.z20", out["cvae_z20_loops"], out["cvae_z20_speedup_of_packed"],
                 out["cvae_z20_cpu_speedup_of_packed"])]  # fmt: skip
    for title, loops, ratio, cpu_ratio in sections:
        if loops:
            print(title)
        for name, r in loops.items():
            extra = (
                f"  ({ratio[name]:.1f}x packed, cpu {cpu_ratio[name]:.1f}x)"
                if name in ratio
                else ""
            )
            print(
                f"  {name:28s} median {r['median_s']:8.3f} s  min {r['min_s']:8.3f} s  "
                f"cpu {r['cpu_median_s']:8.3f} s{extra}"
            )
    oo = out["one_off"]
    print(f"  graphs, batched build        {oo['graphs_batched_s']:8.3f} s")
    if oo["graphs_upstream_style_s"] is not None:
        print(f"  graphs, upstream-style build {oo['graphs_upstream_style_s']:8.3f} s "
              f"(scaled from {oo['graphs_upstream_style_sample']} windows)")  # fmt: skip
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
