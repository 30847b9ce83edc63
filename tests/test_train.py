"""The trainer: resume after SIGKILL, determinism, packing invariance, checkpoints, CLI.

Everything runs on small synthetic scenes built here; no real data is needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import kill_when_marked, random_windows
from torch import nn

from trajbench.cli.cli import main as cli_main
from trajbench.datasets.batch import collate
from trajbench.models.base import BivariateGaussian, ModelMeta
from trajbench.models.checkpoint import load_meta, load_state_dict
from trajbench.models.layers import STGCNBlock, masked
from trajbench.models.losses import bivariate_nll
from trajbench.models.registry import create_model, list_models, register_model
from trajbench.train.config import ConfigError, TrainConfig, parse_assignment
from trajbench.train.train import (
    STATE_FILE,
    OrderedRunningStats,
    TrainData,
    Trainer,
    WindowStore,
    pack,
    train,
)

TESTS_DIR = Path(__file__).resolve().parent
STANDIN = "test_train.noisy_standin"


class NoisyStandIn(nn.Module):
    """Tiny trainable predictor drawing from every RNG the trainer must restore.

    Dropout draws from torch's global RNG and the added noise from ``generator``, so a
    resumed run matches only if both states are saved and restored.
    """

    def __init__(self, dropout: float = 0.2, noise: float = 0.05):
        super().__init__()
        self.block = STGCNBlock(2, 5)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Conv2d(8, 12, 1)  # observed frames -> predicted frames, per agent
        self.noise = noise
        self.meta = ModelMeta(name=STANDIN, description="test stand-in", trainable=True)

    def training_loss(self, batch, *, epoch: int, generator: torch.Generator):
        x = self.block(batch.obs_rel.permute(0, 3, 1, 2), batch.obs_laplacian, batch.mask)
        x = self.drop(x)
        if self.training:
            x = x + self.noise * torch.randn(x.shape, generator=generator)
        x = masked(x, batch.mask)  # (N, 5, 8, V)
        raw = self.head(x.permute(0, 2, 1, 3)).permute(0, 2, 1, 3)  # (N, 5, 12, V)
        g = BivariateGaussian.from_raw(raw.permute(0, 2, 3, 1).unsqueeze(0))
        nll = bivariate_nll(g, batch.fut_rel, batch.mask).mean()
        return nll, {"nll": float(nll.detach())}


if STANDIN not in list_models():
    register_model(STANDIN)(lambda **kw: NoisyStandIn(**kw))


@pytest.fixture(autouse=True)
def one_thread():
    """One thread: reproducible timings on a shared 2-core machine, restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def synthetic_data(n_train: int = 48, n_val: int = 12, seed: int = 0) -> TrainData:
    """Windows with 2 to 9 agents, so steps mix agent counts and need padding."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(2, 10, (n_train + n_val,), generator=g).tolist()
    windows = random_windows(counts, seed)
    return TrainData.from_windows(windows[:n_train], windows[n_train:])


def small_config(out: Path, **kw) -> TrainConfig:
    base = dict(model=STANDIN, epochs=4, batch_size=16, lr=0.01, lr_step=2, num_threads=1)
    return TrainConfig(**{**base, **kw, "out_dir": str(out)})


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "last" / STATE_FILE, weights_only=True)["model"]


def assert_bitwise_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs"


# ------------------------------------------------------------------------- config


def test_config_toml_round_trip_and_clear_errors(tmp_path: Path):
    cfg = TrainConfig(model="cvae_stgcnn.z20", model_kwargs={"recog_dropout": 0.0}, seed=3)
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert TrainConfig.from_toml(path) == cfg
    assert TrainConfig() == TrainConfig.from_dict({})  # defaults are the paper's
    d = TrainConfig()
    assert (d.epochs, d.batch_size, d.lr, d.lr_step, d.lr_gamma) == (250, 128, 0.01, 150, 0.2)
    assert d.grad_clip is None and d.kl_weight_per_epoch == 2e-5
    path.write_text('model = "social_stgcnn"\nlearning_rate = 0.1\n')
    with pytest.raises(ConfigError, match="learning_rate"):
        TrainConfig.from_toml(path)
    with pytest.raises(ConfigError, match="epochs must be int"):
        TrainConfig.from_dict({"epochs": "ten"})
    with pytest.raises(ConfigError, match="packing"):
        TrainConfig(packing="tight")
    assert TrainConfig.from_dict({"lr": 1}).lr == 1.0  # TOML ints are fine for floats
    assert TrainConfig().with_overrides({"seed": 5, "epochs": None}).seed == 5
    assert parse_assignment("model_kwargs={z_len=10}") == ("model_kwargs", {"z_len": 10})
    assert parse_assignment("scene=hotel") == ("scene", "hotel")


# ------------------------------------------------------------------------ packing


def test_pack_partitions_each_step():
    counts = torch.tensor([2, 9, 3, 57, 2, 4, 40, 3, 2, 12])
    for packing in ("window", "pad", "bucket"):
        passes = pack(counts, packing)
        assert sorted(torch.cat(passes).tolist()) == list(range(len(counts)))
    passes = pack(counts, "bucket", overhead=20)
    # cost 20 + n x max per pass: 44 + 44 + 134, less than any other cut
    assert [counts[p].tolist() for p in passes] == [[2, 2, 2, 3, 3, 4], [9, 12], [40, 57]]
    (one,) = pack(counts, "bucket", overhead=10**9)
    assert torch.equal(one, torch.argsort(counts, stable=True))


def test_window_store_batch_equals_collate():
    windows = random_windows([3, 7, 2, 5, 7, 4])
    store = WindowStore(windows)
    idx = torch.tensor([4, 0, 2])
    got, want = store.batch(idx), collate([windows[i] for i in idx.tolist()])
    for name in ("positions", "rel", "laplacian", "mask", "scored"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name


def _one_epoch_grads(model_name: str, packing: str, data: TrainData, **model_kwargs):
    """Gradients of the first step and the weights after one epoch, for one packing."""
    cfg = TrainConfig(
        model=model_name, model_kwargs=model_kwargs, epochs=1, batch_size=16, packing=packing
    )
    trainer = Trainer(cfg, data, progress=False)
    trainer.model.train()
    steps = torch.randperm(len(data.train), generator=torch.Generator().manual_seed(1))[:16]
    seeds = torch.arange(16) * 7919
    with trainer.bn.recording():
        for pos in pack(trainer.train_store.counts[steps], packing):
            trainer.bn.next_pass(pos)
            batch = trainer.train_store.batch(steps[pos])
            loss, _ = trainer._loss(batch, 0, trainer.noise_gen, seeds[pos])
            (loss * pos.numel() / 16).backward()
        trainer.bn.flush()
    grads = {n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
    trainer.model.zero_grad()
    trainer.train_epoch(0)
    return grads, {k: v.clone() for k, v in trainer.model.state_dict().items()}


@pytest.mark.parametrize(
    "model_name,kwargs",
    [(STANDIN, {"dropout": 0.0, "noise": 0.0}), ("social_stgcnn", {}), ("cvae_stgcnn.z10", {})],
)
def test_packing_does_not_change_training(model_name: str, kwargs: dict):
    """One window per forward, one padded forward per step (padded to the step's largest
    window) and agent-count buckets give the same gradients, BatchNorm running
    statistics and weights."""
    if model_name not in list_models():
        pytest.skip(f"{model_name} not registered")
    data = synthetic_data(n_train=40, n_val=4)
    ref_grads, ref_state = _one_epoch_grads(model_name, "window", data, **kwargs)
    for packing in ("pad", "bucket"):
        grads, state = _one_epoch_grads(model_name, packing, data, **kwargs)
        for k in ref_grads:
            torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-5, atol=1e-6, msg=k)
        for k in ref_state:
            torch.testing.assert_close(state[k], ref_state[k], rtol=1e-5, atol=1e-6, msg=k)


def test_running_stats_follow_draw_order_not_pass_order():
    """Running statistics updated in two passes out of order equal those of one pass."""
    data = synthetic_data(n_train=8, n_val=2)
    store = WindowStore(data.train)
    idx = torch.arange(8)
    results = []
    for passes in ([idx], [idx[4:], idx[:4]]):
        torch.manual_seed(0)
        model = create_model("social_stgcnn").train()
        bn = OrderedRunningStats(model)
        with bn.recording():
            for pos in passes:
                bn.next_pass(pos)
                model.training_loss(store.batch(idx[pos]), epoch=0, generator=torch.Generator())
            bn.flush()
        results.append({k: v for k, v in model.state_dict().items() if "running" in k})
    for k in results[0]:
        torch.testing.assert_close(results[1][k], results[0][k], rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------- determinism, resume


def test_same_seed_same_weights_other_seed_others(tmp_path: Path):
    data = synthetic_data()
    a = train(small_config(tmp_path / "a", epochs=2), data=data, progress=False)
    b = train(small_config(tmp_path / "b", epochs=2), data=data, progress=False)
    c = train(small_config(tmp_path / "c", epochs=2, seed=1), data=data, progress=False)
    assert_bitwise_equal(final_weights(a), final_weights(b))
    assert not torch.equal(final_weights(a)["head.weight"], final_weights(c)["head.weight"])
    hist = [json.loads(line) for line in (a / "history.jsonl").read_text().splitlines()]
    hist_b = [json.loads(line) for line in (b / "history.jsonl").read_text().splitlines()]
    assert [h["train_loss"] for h in hist] == [h["train_loss"] for h in hist_b]


CHILD = """
import os, sys, time
from pathlib import Path
sys.path.insert(0, {tests!r})
import test_train as T
from trajbench.train.train import train

marker, kill_at = Path({marker!r}), {kill_at!r}

def wait_for_kill():
    marker.write_text(str(os.getpid()))
    time.sleep(120)  # the parent sends SIGKILL
    sys.exit(3)

if kill_at == "mid_epoch":  # the 2nd training step of the 3rd epoch
    calls, original = [0], T.NoisyStandIn.training_loss
    def training_loss(self, batch, *, epoch, generator):
        if self.training and epoch == 2:
            calls[0] += 1
            if calls[0] == 2:
                wait_for_kill()
        return original(self, batch, epoch=epoch, generator=generator)
    T.NoisyStandIn.training_loss = training_loss
else:  # after the 2nd state.pt is written, before it replaces the 1st
    replaced, original = [0], os.replace
    def replace(src, dst):
        if str(dst).endswith("state.pt"):
            replaced[0] += 1
            if replaced[0] == 2:
                wait_for_kill()
        return original(src, dst)
    os.replace = replace

train(T.small_config(Path({out!r})), resume=True, data=T.synthetic_data(), progress=False)
"""


@pytest.mark.parametrize("kill_at", ["mid_epoch", "mid_checkpoint_write"])
def test_resume_after_sigkill_gives_identical_weights(tmp_path: Path, kill_at: str):
    data = synthetic_data()
    reference = train(small_config(tmp_path / "ref"), data=data, progress=False)

    out, marker = tmp_path / "killed", tmp_path / "marker"
    script = tmp_path / "child.py"
    script.write_text(
        CHILD.format(tests=str(TESTS_DIR), marker=str(marker), kill_at=kill_at, out=str(out))
    )
    kill_when_marked(script, marker, timeout=50)

    saved = torch.load(out / "last" / STATE_FILE, weights_only=True)
    assert 0 < saved["epoch"] < 4  # killed mid-run, after some epochs were saved
    with pytest.raises(FileExistsError):
        train(small_config(out), data=data, progress=False)  # not without --resume
    resumed = train(small_config(out), resume=True, data=data, progress=False)
    assert_bitwise_equal(final_weights(resumed), final_weights(reference))
    assert_bitwise_equal(load_state_dict(resumed / "best"), load_state_dict(reference / "best"))
    epochs = [json.loads(x)["epoch"] for x in (resumed / "history.jsonl").read_text().splitlines()]
    assert epochs == [0, 1, 2, 3]
    assert "resumed after epoch" in (resumed / "train.log").read_text()
    # the provenance keeps who trained the epochs before the kill
    (segment,) = load_meta(resumed / "last")["provenance"]["earlier_segments"]
    assert segment["until_epoch"] == saved["epoch"] - 1 and "machine" in segment


def test_resume_refuses_a_changed_config(tmp_path: Path):
    data = synthetic_data(n_train=16, n_val=4)
    train(small_config(tmp_path / "r", epochs=1), data=data, progress=False)
    with pytest.raises(ConfigError, match="lr"):
        train(small_config(tmp_path / "r", lr=0.5), resume=True, data=data, progress=False)
    # more epochs is fine: the schedule does not depend on the total
    train(small_config(tmp_path / "r", epochs=2), resume=True, data=data, progress=False)


def test_history_records_cpu_seconds_and_a_resume_keeps_older_epochs_as_they_were(
    tmp_path: Path,
):
    """Each epoch records the process's CPU seconds (issue 22); a run resumed from a state
    written before cpu_s existed keeps those epochs wall-only, and adds cpu_s after."""
    data = synthetic_data(n_train=16, n_val=4)
    run = train(small_config(tmp_path / "r", epochs=1), data=data, progress=False)
    (first,) = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert first["cpu_s"] >= 0 and first["time_s"] > 0
    state_path = run / "last" / STATE_FILE
    state = torch.load(state_path, weights_only=True)
    for record in state["history"]:  # as a trainer before issue 22 saved it
        del record["cpu_s"]
    torch.save(state, state_path)
    train(small_config(run, epochs=3), resume=True, data=data, progress=False)
    history = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == [0, 1, 2]
    assert "cpu_s" not in history[0]
    assert history[0] == {k: v for k, v in first.items() if k != "cpu_s"}
    assert all(h["cpu_s"] >= 0 for h in history[1:])


# --------------------------------------------------------------------- checkpoints


def test_checkpoints_round_trip(tmp_path: Path):
    data = synthetic_data()
    run = train(small_config(tmp_path / "run", model="social_stgcnn"), data=data, progress=False)
    hist = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    best_epoch = min(range(len(hist)), key=lambda i: hist[i]["val_loss"])
    assert [h["lr"] for h in hist] == [0.01, 0.01, 0.002, 0.002]  # StepLR(2, 0.2)
    for kind in ("best", "last"):
        weights = torch.load(run / kind / "weights.pt", weights_only=True)
        meta = load_meta(run / kind)
        assert meta["kind"] == kind and meta["model"] == "social_stgcnn"
        assert meta["epoch"] == (best_epoch if kind == "best" else 3)
        assert meta["val_loss"] == hist[meta["epoch"]]["val_loss"]
        prov = meta["provenance"]
        assert {"commit", "torch_version", "machine", "data_sha256", "seeds"} <= set(prov)
        assert prov["data_sha256"] == data.sha256 and meta["seed"] == 0
        cfg = TrainConfig.from_toml(run / kind / "config.toml")
        assert cfg == small_config(tmp_path / "run", model="social_stgcnn")
        model = create_model("social_stgcnn", weights=str(run / kind))
        assert_bitwise_equal(model.state_dict(), weights)
    state = torch.load(run / "last" / STATE_FILE, weights_only=True)
    assert state["epoch"] == 4 and state["best"]["epoch"] == best_epoch
    assert TrainConfig.from_toml(run / "config.toml").model == "social_stgcnn"


# ----------------------------------------------------------------------------- CLI


def _write_scene(root: Path, split: str, seed: int) -> None:
    """An ETH/UCY-format file: 5 people walking 30 frames (frame step 10)."""
    g = torch.Generator().manual_seed(seed)
    lines = []
    for pid in range(5):
        start, vel = torch.rand(2, generator=g) * 8, torch.randn(2, generator=g) * 0.4
        for f in range(30):
            x, y = (start + vel * f + 0.05 * torch.randn(2, generator=g)).tolist()
            lines.append(f"{f * 10}\t{pid + 1}\t{x:.4f}\t{y:.4f}")
    folder = root / "eth_ucy" / "eth" / split
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "synthetic.txt").write_text("\n".join(sorted(lines, key=_frame)) + "\n")


def _frame(line: str) -> float:
    return float(line.split("\t")[0])


def test_cli_trains_from_a_data_root_without_reading_test(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    _write_scene(root, "train", 0)
    _write_scene(root, "val", 1)
    test_dir = root / "eth_ucy" / "eth" / "test"
    test_dir.mkdir()
    (test_dir / "secret.txt").write_text("not a trajectory file\n")  # would fail to parse
    out = tmp_path / "run"
    args = ["train", "--model", "social_stgcnn", "--scene", "eth", "--data-root", str(root)]
    args += ["--epochs", "2", "--out", str(out), "--threads", "1", "--no-progress"]
    assert cli_main([*args, "--set", "batch_size=4"]) == 0
    assert "best: epoch" in capsys.readouterr().out
    meta = load_meta(out / "best")
    assert meta["config"]["batch_size"] == 4
    assert sorted(meta["provenance"]["data_sha256"]) == [
        "eth_ucy/eth/train/synthetic.txt",
        "eth_ucy/eth/val/synthetic.txt",
    ]
    assert cli_main(args) == 2  # the run exists: refuse without --resume
    # resume from the run's own config.toml, extending it by one epoch
    flags = ["train", "--resume", "--out", str(out), "--epochs", "3", "--no-progress"]
    assert cli_main([*flags, "--data-root", str(root)]) == 0
    assert torch.load(out / "last" / STATE_FILE, weights_only=True)["epoch"] == 3


def test_eval_scores_the_val_split_with_model_options(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    _write_scene(root, "val", 1)
    test_dir = root / "eth_ucy" / "eth" / "test"
    test_dir.mkdir(parents=True)
    (test_dir / "secret.txt").write_text("not a trajectory file\n")  # would fail to parse
    args = ["eval", "--model", "constant_velocity_sampled", "--scenes", "eth", "--split", "val"]
    args += ["--data-root", str(root), "--no-progress"]
    outs = []
    for std in ("0.0", "40.0"):
        out = tmp_path / f"cv{std}.json"
        opt = f"heading_std_deg={std}"
        assert cli_main([*args, "--model-option", opt, "--output", str(out)]) == 0
        outs.append(json.loads(out.read_text()))
    assert "split=val" in capsys.readouterr().out
    assert outs[0]["config"]["split"] == "val"
    assert outs[1]["config"]["overrides"] == {"heading_std_deg": 40.0}
    # with no heading noise every sample is the same straight line: best-of-K gains nothing
    ade = [o["scenes"][0]["metrics"]["ade"] for o in outs]
    assert ade[1] < ade[0]
    assert cli_main([*args, "--model-option", "heading_stdd=1.0"]) == 2
    assert (
        "takes no option heading_stdd; it takes: heading_scale, heading_std_deg"
        in capsys.readouterr().err
    )


DIVERGING = "test_train.diverging_standin"


class DivergingStandIn(NoisyStandIn):
    """The stand-in, whose loss turns NaN from epoch 2 on (as an exploding SGD run)."""

    def training_loss(self, batch, *, epoch: int, generator: torch.Generator):
        loss, logs = super().training_loss(batch, epoch=epoch, generator=generator)
        return (loss * float("nan"), logs) if epoch >= 2 else (loss, logs)


if DIVERGING not in list_models():
    register_model(DIVERGING)(lambda **kw: DivergingStandIn(**kw))


def test_a_diverging_run_stops_is_marked_and_is_not_resumed(tmp_path: Path):
    from trajbench.train.campaign import Run, status
    from trajbench.train.train import DIVERGED_FILE, TrainingDiverged

    run_dir = tmp_path / "runs" / DIVERGING / "eth" / "seed0"
    cfg = small_config(run_dir, model=DIVERGING, epochs=6)
    with pytest.raises(TrainingDiverged, match="training loss is nan at epoch 2"):
        train(cfg, data=synthetic_data(), progress=False)
    marker = json.loads((run_dir / DIVERGED_FILE).read_text())
    assert marker["epoch"] == 2 and marker["train_loss"] is None
    history = [json.loads(line) for line in (run_dir / "history.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in history] == [0, 1, 2]  # it stopped at once
    assert load_meta(run_dir / "best")["epoch"] in (0, 1)
    assert status(Run(DIVERGING, "eth", 0), tmp_path) == "diverged"
    (run_dir / DIVERGED_FILE).unlink()  # even without the marker, resuming stops at once
    with pytest.raises(TrainingDiverged, match="epoch 2"):
        train(cfg, resume=True, data=synthetic_data(), progress=False)
    assert torch.load(run_dir / "last" / STATE_FILE, weights_only=True)["epoch"] == 3


def test_latent_command_measures_a_checkpoint_on_val(tmp_path: Path, capsys, monkeypatch):
    from trajbench.models.checkpoint import save_checkpoint
    from trajbench.models.registry import create_model

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    _write_scene(root, "val", 1)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ckpt", create_model("cvae_stgcnn.z10").state_dict(), {})
    out = tmp_path / "latent.json"
    args = ["latent", "--model", "cvae_stgcnn.z10", "--weights", str(tmp_path / "ckpt")]
    args += ["--data-root", str(root), "--samples", "4", "--output", str(out)]
    assert cli_main(args) == 0
    doc = json.loads(out.read_text())
    diag = doc["diagnostics"]["eth"]
    assert diag["num_units"] == 50 and diag["num_samples"] == 4
    assert 0 <= diag["prior_min_fde"] and 0 <= diag["posterior_min_fde"]
    assert doc["config"]["split"] == "val"
    assert list(doc["provenance"]["data_sha256"]) == ["eth_ucy/eth/val/synthetic.txt"]
    assert "min FDE post." in capsys.readouterr().out
    bad = ["latent", "--model", "social_stgcnn", "--weights", "none"]
    with pytest.raises(SystemExit, match="social_stgcnn has no latent"):
        cli_main([*bad, "--data-root", str(root)])
