"""Timing per registered model (``tox -e bench``): size, latency, throughput, training.

The measurements are ``trajbench.bench.timing``'s, run under pytest-benchmark so they land
in its JSON (``reports/timing/benchmarks.json``) with the machine info it records; every
benchmark also stores the parameter count, the torch version and the thread count in its
``extra_info``. ``trajbench.bench.timing.run_timing`` writes the rendered timing table.

- latency: one ``predict(num_samples=1)`` on one prepared ETH test window (batch 1),
  after warm-up: the paper's "inference time per step";
- throughput: ``predict(K=20)`` over the ETH val split in batches of 128 (windows/s in
  ``extra_info``);
- training: one ``trajbench.train.train.Trainer.train_epoch`` on the ETH train split
  with the paper's config (after a warm-up epoch), for trainable models.

``TRAJBENCH_BENCH_THREADS=1`` pins torch to one thread (advisable on a busy machine).
"""

from __future__ import annotations

import os

import pytest
import torch

from trajbench.bench import timing
from trajbench.datasets.scenes import load_split
from trajbench.models.registry import list_models, parameter_count

MODELS = list_models()


@pytest.fixture(scope="module", autouse=True)
def threads():
    before = torch.get_num_threads()
    wanted = int(os.environ.get("TRAJBENCH_BENCH_THREADS", "0"))
    if wanted:
        torch.set_num_threads(wanted)
    yield torch.get_num_threads()
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def eth(data_root):
    return {s: load_split(data_root, "eth", s) for s in ("train", "val", "test")}


@pytest.fixture(scope="module")
def one_window(eth):
    return timing.eval_batch([timing.latency_window(eth["test"])])


@pytest.fixture(scope="module")
def val_batches(eth):
    return timing.eval_batches(eth["val"])


def _info(benchmark, model) -> None:
    benchmark.extra_info.update(
        params=parameter_count(model),
        torch_version=torch.__version__,
        torch_threads=torch.get_num_threads(),
    )


def _mean(benchmark) -> float | None:
    stats = getattr(benchmark, "stats", None)
    return None if stats is None else stats.stats.mean


@pytest.mark.parametrize("name", MODELS)
def test_latency(benchmark, name, one_window):
    model = timing.make_model(name)
    _info(benchmark, model)
    benchmark.extra_info["unit"] = "seconds per predict call (batch 1, 1 sample)"
    benchmark.pedantic(
        timing.predict_once, args=(model, one_window), rounds=20, iterations=10, warmup_rounds=3
    )


@pytest.mark.parametrize("name", MODELS)
def test_throughput(benchmark, name, val_batches):
    model = timing.make_model(name)
    _info(benchmark, model)
    windows = sum(b.batch_size for b in val_batches)
    timing.predict_all(model, val_batches[:1])  # warm-up
    benchmark.pedantic(timing.predict_all, args=(model, val_batches), rounds=3, iterations=1)
    mean = _mean(benchmark)
    benchmark.extra_info["windows"] = windows
    if mean:
        benchmark.extra_info["windows_per_s"] = windows / mean


@pytest.mark.parametrize("name", MODELS)
def test_train_epoch(benchmark, name, eth):
    trainer = timing.make_trainer(name, eth["train"], eth["val"])
    if trainer is None:
        pytest.skip(f"{name} does not train")
    _info(benchmark, trainer.model)
    benchmark.extra_info["windows"] = len(eth["train"])
    trainer.train_epoch(0)  # warm-up
    benchmark.pedantic(trainer.train_epoch, args=(1,), rounds=2, iterations=1)
