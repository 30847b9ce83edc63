"""Many runs in one process: K runs of one model trained as one program (issue 23).

Each run is an ordinary :class:`~trajbench.train.train.Trainer` (its own model, data,
shuffle and noise generators, SGD optimiser, lr schedule, validation seeds, best
checkpoint, divergence check and run folder); only the forward and backward passes are
shared: a step's losses for every run come from one ``models.packed_stack`` computation,
whose backward pass gives each run its own gradient, and each run's optimiser then steps
its own model. A run whose epochs are done, or that diverged, leaves the stack; the
others go on.

Runs may differ in seed, scene (data) and training hyperparameters; they share a model
(name and config), batch size and thread count. Each run folder is what a solo run
writes; its provenance says ``trainer = {"packing": "packed", "stack": [...]}``, the
run folders it shared the stack with.

A kill can stop the stack between two runs' end-of-epoch writes. Before those writes each
run's ``last/state.pt`` is kept as ``last/state.prev.pt``; a resumed stack whose runs
stand one epoch apart takes the ahead ones back one epoch, so every run repeats the epoch
in the same company as before and the result is bit for bit that of an uninterrupted
stack.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn

from trajbench.atomic import atomic_write_bytes, atomic_write_text
from trajbench.bench.device import resolve_device
from trajbench.models import packed_stack
from trajbench.models.checkpoint import load_meta
from trajbench.models.registry import create_model, list_models
from trajbench.train.config import ConfigError, TrainConfig
from trajbench.train.runlock import run_lock
from trajbench.train.train import (
    LOG_FILE,
    STATE_FILE,
    TrainData,
    Trainer,
    TrainingDiverged,
    _accumulate,
    _load_state,
    _means,
    load_data,
    training_settings,
)

log = logging.getLogger("trajbench.train")

PREV_STATE_FILE = "state.prev.pt"
# what stack-mates must share: one model and one step shape
SHARED_KEYS = ("model", "model_kwargs", "batch_size", "packing", "kernel", "num_threads", "device")


def check_stackable(configs: Sequence[TrainConfig]) -> None:
    """A one-line ConfigError unless ``configs`` can train as one stack."""
    if not configs:
        raise ConfigError("a stack needs at least one run")
    first = configs[0].to_dict()
    for c in configs[1:]:
        d = c.to_dict()
        diff = [k for k in SHARED_KEYS if d.get(k) != first.get(k)]
        if diff:
            raise ConfigError(
                f"runs {configs[0].run_dir} and {c.run_dir} cannot share a stack: they differ "
                f"in {', '.join(diff)} (stack-mates share {', '.join(SHARED_KEYS)})"
            )
    dirs = [str(c.run_dir) for c in configs]
    if len(set(dirs)) != len(dirs):
        raise ConfigError(f"a stack names one run folder twice: {dirs}")
    if configs[0].packing != "packed" or resolve_device(configs[0].device).type != "cpu":
        raise ConfigError("stacked training is the packed trainer on the CPU (packing = 'packed')")


class StackTrainer:
    """K :class:`Trainer` s whose steps are computed together (module docstring)."""

    def __init__(self, trainers: list[Trainer]):
        self.trainers = trainers
        lead = trainers[0]
        if not all(t.packed for t in trainers) or not packed_stack.supports(lead.model):
            raise ConfigError(f"model {lead.config.model!r} has no stacked training form")
        self.graph_frames = lead.graph_frames
        mates = [str(t.run_dir) for t in trainers]
        for t in trainers:
            t.provenance = {
                **t.provenance,
                "trainer": {"packing": "packed", "stack": mates, "stack_size": len(mates)},
            }

    # -- one epoch of every active run
    def train_epoch(self, active: list[int]) -> dict[int, dict[str, float]]:
        ts = [self.trainers[i] for i in active]
        perms, steps = [], []
        for t in ts:
            t.model.train()
            perms.append(torch.randperm(len(t.train_store), generator=t.shuffle_gen))
            steps.append(math.ceil(len(t.train_store) / t.config.batch_size))
        totals: list[dict[str, float]] = [{} for _ in ts]
        for s in range(max(steps)):
            now = [j for j in range(len(ts)) if s < steps[j]]
            idx, seeds = [], []
            for j in now:
                bs = ts[j].config.batch_size
                step = perms[j][s * bs : (s + 1) * bs]
                idx.append(step)
                seeds.append(torch.randint(0, 2**62, (step.numel(),), generator=ts[j].noise_gen))
                ts[j].optimizer.zero_grad(set_to_none=True)
            sub = [ts[j] for j in now]
            losses, logs = self._losses(sub, "train", idx, torch.cat(seeds))
            losses.sum().backward()
            self._stack.scatter_grads()
            for j, t, log_, step in zip(now, sub, logs, idx, strict=True):
                _accumulate(totals[j], log_["loss"], log_, step.numel())
                if t.config.grad_clip is not None:
                    nn.utils.clip_grad_norm_(t.model.parameters(), t.config.grad_clip)
                t.optimizer.step()
        return {i: _means(totals[j], len(ts[j].train_store)) for j, i in enumerate(active)}

    def _losses(self, ts: list[Trainer], split: str, idx, seeds):
        self._stack = packed_stack.Stack([t.model for t in ts])
        stores = [t.packed_train if split == "train" else t.packed_val for t in ts]
        sb = packed_stack.stack_batch(stores, idx, self.graph_frames)
        return packed_stack.training_losses(
            self._stack, sb, epochs=[t.epoch for t in ts], window_seeds=seeds
        )

    @torch.no_grad()
    def validate(self, active: list[int]) -> dict[int, dict[str, float]]:
        ts = [self.trainers[i] for i in active]
        for t in ts:
            t.model.eval()
        totals: list[dict[str, float]] = [{} for _ in ts]
        for p in range(max(len(t.val_passes) for t in ts)):
            now = [j for j in range(len(ts)) if p < len(ts[j].val_passes)]
            idx = [ts[j].val_passes[p] for j in now]
            seeds = torch.cat([ts[j].val_seeds[i] for j, i in zip(now, idx, strict=True)])
            _, logs = self._losses([ts[j] for j in now], "val", idx, seeds)
            for j, log_, i in zip(now, logs, idx, strict=True):
                _accumulate(totals[j], log_["loss"], log_, i.numel())
        return {i: _means(totals[j], len(ts[j].val_store)) for j, i in enumerate(active)}

    # -- the runs
    def active(self) -> list[int]:
        return [
            i
            for i, t in enumerate(self.trainers)
            if t.epoch < t.config.epochs and not getattr(t, "stopped", False)
        ]

    def run(self, handlers: list[logging.Handler]) -> list[Path]:
        while active := self.active():
            t0, c0 = time.perf_counter(), time.process_time()
            lrs = {i: self.trainers[i].optimizer.param_groups[0]["lr"] for i in active}
            train_stats = self.train_epoch(active)
            t1 = time.perf_counter()
            for i in active:
                self.trainers[i].scheduler.step()
            val_stats = self.validate(active)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            for i in active:  # the commit points of the epoch start here (module docstring)
                _keep_previous_state(self.trainers[i].run_dir)
            for i in active:
                t = self.trainers[i]
                record = {
                    "epoch": t.epoch,
                    "lr": lrs[i],
                    "train_loss": train_stats[i]["loss"],
                    "val_loss": val_stats[i]["loss"],
                    "train": train_stats[i],
                    "val": val_stats[i],
                    # a run's share of the stack's epoch (what campaign estimates read)
                    "train_s": (t1 - t0) / len(active),
                    "time_s": wall / len(active),
                    "stack_time_s": wall,
                    "cpu_s": cpu / len(active),
                    "stack_cpu_s": cpu,
                    "stack_size": len(active),
                }
                with _only(handlers[i]):
                    try:
                        t._end_epoch(t.epoch, record)
                    except TrainingDiverged:
                        t.stopped = True  # the others go on; the campaign sees diverged.json
        for t, h in zip(self.trainers, handlers, strict=True):
            with _only(h):
                log.info(
                    "done: best epoch %d, val %s %.6f",
                    t.best["epoch"], t.config.select_on, t.best["value"],
                )  # fmt: skip
        return [t.run_dir for t in self.trainers]


def _keep_previous_state(run_dir: Path) -> None:
    state = run_dir / "last" / STATE_FILE
    if state.is_file():
        atomic_write_bytes(run_dir / "last" / PREV_STATE_FILE, state.read_bytes())


@contextmanager
def _only(handler: logging.Handler) -> Iterator[None]:
    """Log lines of one run go to its own train.log only."""
    others = [h for h in log.handlers if isinstance(h, _RunHandler) and h is not handler]
    for h in others:
        log.removeHandler(h)
    try:
        yield
    finally:
        for h in others:
            log.addHandler(h)


class _RunHandler(logging.FileHandler):
    """A run's train.log (told apart from other handlers of the logger)."""


def train_stack(
    configs: Sequence[TrainConfig],
    *,
    resume: bool = False,
    data: Sequence[TrainData] | None = None,
    progress: bool = False,
) -> list[Path]:
    """Train ``configs`` as one stack; returns their run folders (see ``train.train``:
    the same files, one folder per run, each locked for the whole stack)."""
    configs = list(configs)
    for c in configs:
        if c.model not in list_models():
            create_model(c.model)
    check_stackable(configs)
    with ExitStack() as locks:
        for c in configs:
            locks.enter_context(run_lock(c.run_dir))
        return _train_stack_locked(configs, resume=resume, data=data, progress=progress)


def _train_stack_locked(configs, *, resume, data, progress) -> list[Path]:
    for c in configs:
        if (c.run_dir / "last" / STATE_FILE).is_file() and not resume:
            raise FileExistsError(
                f"{c.run_dir} already holds a training run; pass --resume to continue it or "
                "choose another --out"
            )
    handlers = []
    for c in configs:
        c.run_dir.mkdir(parents=True, exist_ok=True)
        h = _RunHandler(c.run_dir / LOG_FILE)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(h)
        handlers.append(h)
    log.setLevel(logging.INFO)
    try:
        with training_settings(configs[0].num_threads):
            trainers, loaded = [], {}
            for j, c in enumerate(configs):
                if data is not None:
                    d = data[j]
                else:  # one scene's splits read once
                    key = (c.scene, c.data_root, c.strict)
                    d = loaded[key] = loaded.get(key) or load_data(c)
                with _only(handlers[j]):
                    log.info(
                        "run %s: %d train / %d val windows, in a stack of %d",
                        c.run_dir, len(d.train), len(d.val), len(configs),
                    )  # fmt: skip
                same = [t for t in trainers if t.data.sha256 == d.sha256]
                like = same[0] if same else None  # one scene's windows stored once
                trainers.append(Trainer(c, d, progress=progress, like=like))
            stack = StackTrainer(trainers)
            _resume(trainers, handlers)
            for c in configs:
                atomic_write_text(c.run_dir / "config.toml", c.to_toml())
            return stack.run(handlers)
    except BaseException:
        log.exception("stacked training failed")
        raise
    finally:
        for h in handlers:
            log.removeHandler(h)
            h.close()


def _resume(trainers: list[Trainer], handlers: list[logging.Handler]) -> None:
    """Load each run's last state; runs one epoch ahead of the others go back to their
    previous state (a kill between the runs' end-of-epoch writes)."""
    states: list[dict[str, Any] | None] = []
    for t in trainers:
        path = t.run_dir / "last" / STATE_FILE
        states.append(_load_state(path) if path.is_file() else None)
    epochs = [s["epoch"] if s else 0 for s in states]
    unfinished = [e for e, t in zip(epochs, trainers, strict=True) if e < t.config.epochs]
    low = min(unfinished, default=0)
    for j, t in enumerate(trainers):
        if states[j] is not None and epochs[j] == low + 1 and epochs[j] <= t.config.epochs:
            prev = t.run_dir / "last" / PREV_STATE_FILE
            back = _load_state(prev) if prev.is_file() else None
            if back is not None and back["epoch"] == low:
                states[j] = back
        if states[j] is None:
            continue
        t.load_state_dict(states[j])
        t.note_resume(load_meta(t.run_dir / "last"))
        with _only(handlers[j]):
            log.info("resumed after epoch %d", t.epoch - 1)
            try:
                t.check_not_diverged()
            except TrainingDiverged:
                t.stopped = True
