"""Stacked training (models/packed_stack.py, train/stack.py): K runs in one program.

Reference: each run alone on the packed path (``tests/test_packed.py`` ties that to the
one-window-at-a-time loop), in float64, where the stacked and solo computations must agree
to rounding; in float32 a stacked run is to be no further from float64 than the padded float32
trainer is (as ``tests/test_packed.py`` asks of the packed path): float32 rounding,
amplified where a PReLU input sits near its kink, differs between any two float32
computations of the same step."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from helpers import random_windows

from trajbench.models import packed, packed_stack
from trajbench.models.registry import create_model
from trajbench.train.config import ConfigError, TrainConfig
from trajbench.train.stack import PREV_STATE_FILE, StackTrainer, check_stackable, train_stack
from trajbench.train.train import STATE_FILE, TrainData, Trainer, WindowStore, train

MODELS = ["social_stgcnn", "cvae_stgcnn.z10", "spp_cvae", "cvae_stgcnn.z10:keyed"]
VARIANTS = ["cvae_stgcnn_klbal.z10", "spp_cvae.kl_agent", "spp_cvae.bounded_logvar"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _model(name: str, k: int, dtype: torch.dtype):
    name, _, rng = name.partition(":")
    torch.manual_seed(k)
    return create_model(name, **({"rng": rng} if rng else {})).train().to(dtype)


def _steps():
    """Three runs' steps: different windows, sizes (12, 9, 12) and agent counts."""
    out = []
    for k, n in enumerate((12, 9, 12)):
        g = torch.Generator().manual_seed(k)
        counts = torch.randint(1, 10, (n,), generator=g).tolist()
        store = WindowStore(random_windows(counts, 100 * k))
        out.append((store.packed(), torch.randperm(n, generator=g), store))
    return out


def _seeds(k: int, n: int) -> torch.Tensor:
    return torch.arange(n) * 7919 + 3 + k


def _grads(m):
    return {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}


def _solo(name, dtype, steps, k):
    m = _model(name, k, dtype)
    store, order, _ = steps[k]
    pb = store.batch(order, packed.graph_frames(m), dtype=dtype)
    loss, _ = packed.training_loss(
        m, pb, epoch=3 + k, generator=torch.Generator(), window_seeds=_seeds(k, order.numel())
    )
    loss.backward()
    return float(loss.detach()), _grads(m), m


def _padded(name, dtype, steps, k):
    m = _model(name, k, dtype)
    _, order, store = steps[k]
    kw = {"window_seeds": _seeds(k, order.numel())} if hasattr(m, "kl_anneal") else {}
    loss, _ = m.training_loss(store.batch(order), epoch=3 + k, generator=torch.Generator(), **kw)
    loss.backward()
    return float(loss.detach()), _grads(m), m


def _stacked(name, dtype, steps, runs):
    models = [_model(name, k, dtype) for k in runs]
    s = packed_stack.Stack(models)
    sb = packed_stack.stack_batch(
        [steps[k][0] for k in runs], [steps[k][1] for k in runs],
        packed.graph_frames(models[0]), dtype=dtype,
    )  # fmt: skip
    seeds = torch.cat([_seeds(k, steps[k][1].numel()) for k in runs])
    losses, _ = packed_stack.training_losses(
        s, sb, epochs=[3 + k for k in runs], window_seeds=seeds
    )
    losses.sum().backward()
    s.scatter_grads()
    return [(float(v), _grads(m), m) for v, m in zip(losses.detach(), models, strict=True)]


def _err(grads, ref) -> float:
    scale = max(float(g.abs().max()) for g in ref.values())
    return max(float((grads[n].double() - ref[n].double()).abs().max()) for n in ref) / scale


@pytest.mark.parametrize("name", MODELS + VARIANTS)
def test_stacked_step_equals_each_run_alone(name):
    """float64: each run's loss, gradients and BatchNorm running statistics in a stack of
    three equal its solo packed step to rounding; float32: the stacked-vs-solo gap is
    within the float32 solo run's own distance from float64."""
    steps = _steps()
    got = _stacked(name, torch.float64, steps, [0, 1, 2])
    for k in range(3):
        loss, grads, m = _solo(name, torch.float64, steps, k)
        assert got[k][0] == pytest.approx(loss, rel=1e-12)
        assert _err(got[k][1], grads) < 1e-12
        for (n, a), b in zip(got[k][2].named_buffers(), m.buffers(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14, msg=n)
    got32 = _stacked(name, torch.float32, steps, [0, 1, 2])
    for k in range(3):
        ref = _solo(name, torch.float64, steps, k)
        padded32 = _padded(name, torch.float32, steps, k)
        assert _err(got32[k][1], ref[1]) <= max(2 * _err(padded32[1], ref[1]), 1e-6)
        assert got32[k][0] == pytest.approx(ref[0], rel=1e-6)


@pytest.mark.parametrize("name", ["social_stgcnn", "cvae_stgcnn.z10"])
def test_a_run_does_not_depend_on_its_stack_mates(name):
    """Run 0 alone, with run 1, with runs 1 and 2: the same numbers up to rounding."""
    steps = _steps()
    alone = _stacked(name, torch.float64, steps, [0])[0]
    for runs in ([0, 1], [0, 2, 1]):
        with_mates = _stacked(name, torch.float64, steps, runs)[0]
        assert with_mates[0] == pytest.approx(alone[0], rel=1e-12)
        assert _err(with_mates[1], alone[1]) < 1e-12


@pytest.mark.parametrize("name", ["social_stgcnn", "cvae_stgcnn.z10", "spp_cvae"])
def test_a_diverged_mate_does_not_reach_a_runs_numbers(name):
    """Three runs by rows: the fewest (a), a diverged one with NaN weights (b), the most
    (c), so that a's and b's blocks both have padding rows: a's loss and gradients are
    those it has alone, finite."""
    steps = _steps()
    rows = [int(s[0].counts[s[1]].sum()) for s in steps]
    a, b, c = sorted(range(3), key=rows.__getitem__)
    assert rows[a] < rows[b] < rows[c]
    alone = _stacked(name, torch.float64, steps, [a])[0]
    runs = [a, b, c]
    models = [_model(name, k, torch.float64) for k in runs]
    with torch.no_grad():
        for p in models[1].parameters():
            p.fill_(float("nan"))
    s = packed_stack.Stack(models)
    sb = packed_stack.stack_batch(
        [steps[k][0] for k in runs], [steps[k][1] for k in runs],
        packed.graph_frames(models[0]), dtype=torch.float64,
    )  # fmt: skip
    seeds = torch.cat([_seeds(k, steps[k][1].numel()) for k in runs])
    losses, _ = packed_stack.training_losses(
        s, sb, epochs=[3 + k for k in runs], window_seeds=seeds
    )
    losses.sum().backward()
    s.scatter_grads()
    assert float(losses[0].detach()) == pytest.approx(alone[0], rel=1e-12)
    assert _err(_grads(models[0]), alone[1]) < 1e-12


def _data(seed: int) -> TrainData:
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(2, 10, (40 + 3 * seed,), generator=g).tolist()
    windows = random_windows(counts, seed)
    return TrainData.from_windows(windows[: 32 + seed], windows[32 + seed :])


@pytest.mark.parametrize("name", ["social_stgcnn", "cvae_stgcnn.z10"])
def test_one_stacked_epoch_matches_solo_trainers(name):
    """Three runs (own seeds, own data sizes) for one epoch, stacked vs one by one: the
    same training and validation losses and weights up to float32 rounding."""
    cfgs = [TrainConfig(model=name, epochs=1, batch_size=16, seed=k) for k in range(3)]
    data = [_data(k) for k in range(3)]
    solo = []
    for c, d in zip(cfgs, data, strict=True):
        t = Trainer(c, d, progress=False)
        solo.append((t.train_epoch(0), t.validate(0), copy.deepcopy(t.model.state_dict())))
    stack = StackTrainer([Trainer(c, d, progress=False) for c, d in zip(cfgs, data, strict=True)])
    train_stats, val_stats = stack.train_epoch([0, 1, 2]), stack.validate([0, 1, 2])
    for k, (s_train, s_val, s_state) in enumerate(solo):
        assert train_stats[k]["loss"] == pytest.approx(s_train["loss"], rel=1e-5)
        assert val_stats[k]["loss"] == pytest.approx(s_val["loss"], rel=1e-5)
        state = stack.trainers[k].model.state_dict()
        for n in s_state:
            torch.testing.assert_close(state[n], s_state[n], rtol=1e-4, atol=1e-5, msg=n)


def _weights(d):
    return torch.load(d / "last" / STATE_FILE, weights_only=True)["model"]


def test_stacked_runs_write_run_folders_and_resume_bit_identically(tmp_path):
    """A stack of two runs trained 3 epochs; the same stopped after 2 and resumed; the
    same with one run's epoch-2 state lost (a kill between the runs' writes): the same
    weights bit for bit. Each folder is a run folder naming its stack-mate."""
    base = dict(model="cvae_stgcnn.z10", batch_size=16, num_threads=1)
    data = [_data(0), _data(1)]

    def cfgs(tag, epochs):
        return [
            TrainConfig(**base, seed=k, epochs=epochs, out_dir=str(tmp_path / tag / f"s{k}"))
            for k in range(2)
        ]

    full = train_stack(cfgs("full", 3), data=data)
    part = cfgs("part", 2)
    train_stack(part, data=data)
    resumed = train_stack([c.with_overrides({"epochs": 3}) for c in part], resume=True, data=data)
    lost = cfgs("lost", 2)
    train_stack(lost, data=data)
    run1 = lost[1].run_dir / "last"
    (run1 / STATE_FILE).write_bytes((run1 / PREV_STATE_FILE).read_bytes())  # back to epoch 1
    relost = train_stack([c.with_overrides({"epochs": 3}) for c in lost], resume=True, data=data)
    for k in range(2):
        ref = _weights(full[k])
        for other in (resumed[k], relost[k]):
            got = _weights(other)
            assert all(torch.equal(ref[n], got[n]) for n in ref), other
        meta = (full[k] / "last" / "meta.json").read_text()
        assert str(full[1 - k]) in meta and '"stack_size": 2' in meta
        assert (full[k] / "best" / "weights.pt").is_file()
        assert len((full[k] / "history.jsonl").read_text().splitlines()) == 3
    # each run records its share of the stack's epoch, wall and CPU (issue 22)
    lines = [(full[k] / "history.jsonl").read_text().splitlines() for k in range(2)]
    for a, b in zip(*lines, strict=True):
        a, b = json.loads(a), json.loads(b)
        assert a["stack_size"] == 2 and a["stack_cpu_s"] == b["stack_cpu_s"] >= 0
        assert a["cpu_s"] == b["cpu_s"] == pytest.approx(a["stack_cpu_s"] / 2)
        assert a["time_s"] == pytest.approx(a["stack_time_s"] / 2)


def test_stack_matches_solo_train_within_tolerance(tmp_path):
    """``train_stack`` and ``train`` of the same config, 2 epochs: weights agree to float32
    rounding (the stack's epoch loop is the solo one)."""
    cfg = TrainConfig(model="social_stgcnn", batch_size=16, num_threads=1, epochs=2, seed=3)
    d = _data(0)
    solo = train(cfg.with_overrides({"out_dir": str(tmp_path / "solo")}), data=d, progress=False)
    stack = train_stack([cfg.with_overrides({"out_dir": str(tmp_path / "stack")})], data=[d])
    a, b = _weights(solo), _weights(stack[0])
    for n in a:
        torch.testing.assert_close(a[n], b[n], rtol=1e-4, atol=1e-5, msg=n)


def test_stack_mates_must_share_the_model_and_step_shape():
    a = TrainConfig(model="social_stgcnn", out_dir="/tmp/x/a")
    with pytest.raises(ConfigError, match="differ in model"):
        check_stackable([a, a.with_overrides({"model": "cvae_stgcnn.z10", "out_dir": "/tmp/x/b"})])
    with pytest.raises(ConfigError, match="twice"):
        check_stackable([a, a])
    check_stackable([a, a.with_overrides({"seed": 1, "scene": "hotel", "out_dir": "/tmp/x/b"})])


def test_train_stack_command_trains_two_scenes_in_one_process(tmp_path):
    """``trajbench train-stack`` with runs of two scenes (different data): two ordinary
    run folders, each naming the other as its stack-mate."""
    from synthetic_root import synthetic_root

    from trajbench.cli.cli import main

    root = synthetic_root(tmp_path / "data")
    a, b = tmp_path / "runs" / "a", tmp_path / "runs" / "b"
    args = ["train-stack", "--model", "social_stgcnn", "--epochs", "1", "--threads", "1"]
    args += ["--data-root", str(root), "--set", "batch_size=8", f"eth:0:{a}", f"hotel:1:{b}"]
    assert main(args) == 0
    for run, mate, scene in ((a, b, "eth"), (b, a, "hotel")):
        meta = (run / "last" / "meta.json").read_text()
        assert str(mate) in meta and f'"scene": "{scene}"' in meta
        assert (run / "best" / "weights.pt").is_file() and (run / "config.toml").is_file()
    assert main(args) == 2  # the folders hold runs: --resume or another --out


def test_a_run_that_diverges_leaves_the_stack_and_the_others_finish(tmp_path):
    """Run b (lr 1e9) diverges: it stops with diverged.json, run a trains its epochs and
    ends where it ends alone."""
    base = dict(model="social_stgcnn", batch_size=16, num_threads=1, epochs=3)
    a = TrainConfig(**base, seed=0, out_dir=str(tmp_path / "a"))
    b = TrainConfig(**base, seed=1, lr=1e9, out_dir=str(tmp_path / "b"))
    data = [_data(0), _data(1)]
    train_stack([a, b], data=data)
    assert (b.run_dir / "diverged.json").is_file()
    assert not (a.run_dir / "diverged.json").is_file()
    assert len((a.run_dir / "history.jsonl").read_text().splitlines()) == 3
    alone = train(a.with_overrides({"out_dir": str(tmp_path / "alone")}), data=data[0],
                  progress=False)  # fmt: skip
    ref, got = _weights(alone), _weights(a.run_dir)
    for n in ref:
        torch.testing.assert_close(got[n], ref[n], rtol=1e-4, atol=1e-5, msg=n)
