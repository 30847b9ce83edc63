"""The packed training path equals one-window-at-a-time training (models/packed.py).

Reference: the models' own ``training_loss`` called on one window at a time, in float64
(upstream's loop: one window per forward, BatchNorm statistics per window, the step's
loss the mean of the windows' losses). Synthetic scenes only; no real data needed.
"""

from __future__ import annotations

import copy

import pytest
import torch
from helpers import random_windows

from trajbench.datasets.batch import TrajBatch, collate
from trajbench.models import packed
from trajbench.models.registry import create_model
from trajbench.train.config import TrainConfig
from trajbench.train.train import TrainData, Trainer, WindowStore, train

MODELS = [
    "social_stgcnn",
    "cvae_stgcnn.z10",
    "spp_cvae",
    "cvae_stgcnn_klbal.z10",
    "spp_cvae.kl_agent",
    "spp_cvae.bounded_logvar",
    "cvae_stgcnn.z10:keyed",  # rng="keyed": one draw call per step
    "spp_cvae:keyed",
]
EPOCH = 3  # w_KL > 0, so the KL term's gradient is checked too


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def scene():
    """12 windows with 1 to 9 agents (1 agent: a window whose TXP convs see no neighbour)."""
    g = torch.Generator().manual_seed(0)
    counts = torch.randint(1, 10, (12,), generator=g).tolist()
    windows = random_windows(counts, 0)
    order = torch.randperm(len(windows), generator=g)
    return windows, WindowStore(windows), order


def _double(b: TrajBatch) -> TrajBatch:
    names = ("positions", "rel", "laplacian", "mask", "scored")
    fields = {n: getattr(b, n) for n in names}
    fields = {n: t.double() if t.is_floating_point() else t for n, t in fields.items()}
    return TrajBatch(**fields, obs_len=b.obs_len)


def _seeds(n: int) -> torch.Tensor:
    return torch.arange(n) * 7919 + 3


def _loop_loss(model, windows, order, dtype):
    """Mean over windows of the model's loss on each window alone (upstream's loop)."""
    seeds, total = _seeds(len(order)), 0
    for k, i in enumerate(order.tolist()):
        b = collate([windows[i]])
        b = _double(b) if dtype == torch.float64 else b
        kw = {"window_seeds": seeds[k : k + 1]} if hasattr(model, "kl_anneal") else {}
        loss, _ = model.training_loss(b, epoch=EPOCH, generator=torch.Generator(), **kw)
        total = total + loss
    return total / len(order)


def _packed_loss(model, store, order, dtype):
    pb = store.packed().batch(order, packed.graph_frames(model), dtype=dtype)
    loss, _ = packed.training_loss(
        model, pb, epoch=EPOCH, generator=torch.Generator(), window_seeds=_seeds(len(order))
    )
    return loss


def _model(name):
    """``name`` or ``name:keyed`` (the CVAE with rng="keyed")."""
    name, _, rng = name.partition(":")
    return create_model(name, **({"rng": rng} if rng else {}))


def _run(name, dtype, fn):
    torch.manual_seed(0)
    model = _model(name).train().to(dtype)
    loss = fn(model)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    running = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    return float(loss.detach()), grads, running


def _grad_error(grads, ref) -> float:
    """Largest gradient difference, relative to the largest reference gradient entry
    (BatchNorm makes some gradients zero in exact arithmetic; a per-tensor relative
    error of those is noise over noise)."""
    scale = max(float(g.abs().max()) for g in ref.values())
    return max(float((grads[k].double() - ref[k]).abs().max()) for k in ref) / scale


@pytest.mark.parametrize("name", MODELS)
def test_packed_float64_equals_one_window_at_a_time(scene, name):
    """Same maths: in float64 the two agree to rounding (loss, gradients and BatchNorm
    running statistics updated window after window in the step's order)."""
    windows, store, order = scene
    ref = _run(name, torch.float64, lambda m: _loop_loss(m, windows, order, torch.float64))
    got = _run(name, torch.float64, lambda m: _packed_loss(m, store, order, torch.float64))
    assert got[0] == pytest.approx(ref[0], rel=1e-10)
    assert _grad_error(got[1], ref[1]) < 1e-8
    for k in ref[2]:
        torch.testing.assert_close(got[2][k], ref[2][k], rtol=1e-10, atol=1e-12, msg=k)


@pytest.mark.parametrize("name", MODELS)
def test_packed_float32_is_as_close_to_float64_as_the_padded_trainer(scene, name):
    """float32 packed: loss within 1e-6 relative of float64, gradients no further from
    float64 than today's padded (bucketed) float32 trainer is."""
    windows, store, order = scene
    ref = _run(name, torch.float64, lambda m: _loop_loss(m, windows, order, torch.float64))
    got = _run(name, torch.float32, lambda m: _packed_loss(m, store, order, torch.float32))

    def padded(m):
        seeds = _seeds(len(order))
        kw = {"window_seeds": seeds} if hasattr(m, "kl_anneal") else {}
        loss, _ = m.training_loss(
            store.batch(order), epoch=EPOCH, generator=torch.Generator(), **kw
        )
        return loss

    old = _run(name, torch.float32, padded)
    assert got[0] == pytest.approx(ref[0], rel=1e-6)
    new_err, old_err = _grad_error(got[1], ref[1]), _grad_error(old[1], ref[1])
    print(f"{name}: gradient error vs float64: packed {new_err:.2e}, padded {old_err:.2e}")
    # float32 rounding differs run to run of the formula: allow 2x and an absolute floor
    assert new_err <= max(2 * old_err, 1e-6)


def test_unsupported_models_fall_back_to_buckets():
    assert packed.supports(create_model("social_stgcnn"))
    assert packed.supports(create_model("cvae_stgcnn.z20"))
    assert not packed.supports(create_model("cvae_stgcnn.z20", rng="batch"))
    assert not packed.supports(create_model("constant_velocity"))
    assert packed.supports(create_model("cvae_stgcnn.z20", rng="keyed"))
    for name in ("cvae_stgcnn_klbal.z20", "spp_cvae.kl_agent", "spp_cvae.bounded_logvar"):
        assert packed.supports(create_model(name)), name


def _data(seed: int = 0) -> TrainData:
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(2, 10, (40,), generator=g).tolist()
    windows = random_windows(counts, seed)
    return TrainData.from_windows(windows[:32], windows[32:])


@pytest.mark.parametrize("name", ["social_stgcnn", "cvae_stgcnn.z10"])
def test_packed_trainer_matches_the_bucketed_one(name):
    """One epoch, packed vs bucketed (same shuffle, same per-window seeds): the same
    losses and weights up to float32 rounding."""
    data, states, stats = _data(), [], []
    for packing in ("packed", "bucket"):
        cfg = TrainConfig(model=name, epochs=1, batch_size=16, packing=packing)
        trainer = Trainer(cfg, data, progress=False)
        assert trainer.packed == (packing == "packed")
        stats.append((trainer.train_epoch(0), trainer.validate(0)))
        states.append(copy.deepcopy(trainer.model.state_dict()))
    (a_train, a_val), (b_train, b_val) = stats
    assert a_train["loss"] == pytest.approx(b_train["loss"], rel=1e-5)
    assert a_val["loss"] == pytest.approx(b_val["loss"], rel=1e-5)
    for k in states[0]:
        torch.testing.assert_close(states[0][k], states[1][k], rtol=1e-4, atol=1e-5, msg=k)


def test_packed_training_is_deterministic_and_resumes_bit_identically(tmp_path):
    """Seeded packed training gives the same weights bit for bit, and a run stopped after
    one epoch and resumed ends where an uninterrupted one does."""
    data = _data()
    base = dict(model="cvae_stgcnn.z10", batch_size=16, num_threads=1)
    full = train(TrainConfig(**base, epochs=2, out_dir=str(tmp_path / "a")), data=data,
                 progress=False)  # fmt: skip
    again = train(TrainConfig(**base, epochs=2, out_dir=str(tmp_path / "b")), data=data,
                  progress=False)  # fmt: skip
    part = TrainConfig(**base, epochs=1, out_dir=str(tmp_path / "c"))
    train(part, data=data, progress=False)
    resumed = train(part.with_overrides({"epochs": 2}), resume=True, data=data, progress=False)
    states = [
        torch.load(d / "last" / "state.pt", weights_only=True)["model"]
        for d in (full, again, resumed)
    ]
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k
        assert torch.equal(states[0][k], states[2][k]), k
