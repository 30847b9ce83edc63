"""--device plumbing, tested on the CPU: parsing, clear errors, provenance. No GPU needed."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import random_windows

from trajbench.bench.device import DeviceError, resolve_device
from trajbench.bench.provenance import provenance
from trajbench.bench.run_eval import EvalSpec, run_eval
from trajbench.cli.cli import main as cli_main
from trajbench.train.campaign import Run, command, train_flags
from trajbench.train.config import ConfigError, TrainConfig
from trajbench.train.train import TrainData, Trainer, train

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def _data() -> TrainData:
    windows = random_windows([2, 3, 4, 5, 3, 2, 4, 3], 0)
    return TrainData.from_windows(windows[:6], windows[6:])


def test_cpu_is_the_default_and_bad_names_are_refused():
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    for bad in ("gpu", "tpu", "cuda:x"):
        with pytest.raises(DeviceError, match="expected cpu, cuda or cuda:N"):
            resolve_device(bad)
    with pytest.raises(ConfigError, match="device must be cpu, cuda or cuda:N"):
        TrainConfig(device="gpu")


@no_cuda
@pytest.mark.parametrize("name", ["cuda", "cuda:1"])
def test_unavailable_cuda_is_a_clear_error(name):
    with pytest.raises(DeviceError, match=f"--device {name}: CUDA is not available here"):
        resolve_device(name)


@no_cuda
def test_train_and_eval_refuse_unavailable_cuda_before_any_work(tmp_path: Path, capsys):
    cfg = TrainConfig(model="social_stgcnn", epochs=1, batch_size=4, device="cuda",
                      out_dir=str(tmp_path / "run"))  # fmt: skip
    with pytest.raises(DeviceError, match="use --device cpu"):
        train(cfg, data=_data(), progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(DeviceError):
        run_eval(EvalSpec(model="constant_velocity", scenes=["eth"], device="cuda"), tmp_path)
    for argv in (
        ["train", "--model", "social_stgcnn", "--device", "cuda", "--out", str(tmp_path / "x")],
        ["eval", "--model", "constant_velocity", "--device", "cuda"],
        ["compare", "constant_velocity", "constant_velocity", "--device", "cuda"],
    ):
        assert cli_main(argv) == 2
        assert "CUDA is not available here" in capsys.readouterr().err


def test_device_is_in_the_provenance_and_resumable(tmp_path: Path):
    assert provenance(config={}, data_sha256={}, seeds=[0])["device"] == "cpu"
    cfg = TrainConfig(model="social_stgcnn", epochs=1, batch_size=4, out_dir=str(tmp_path))
    trainer = Trainer(cfg.with_overrides({"device": "cpu"}), _data(), progress=False)
    assert trainer.provenance["device"] == "cpu"
    # a run started without --device resumes with --device cpu (and back)
    train(cfg, data=_data(), progress=False)
    out = train(cfg.with_overrides({"epochs": 2, "device": "cpu"}), resume=True, data=_data(),
                progress=False)  # fmt: skip
    assert (out / "last" / "state.pt").is_file()


def test_campaign_passes_the_device_to_every_run(tmp_path: Path):
    run = Run("social_stgcnn", "eth", 0)
    assert "--device" not in command(run, tmp_path, None, False)
    cmd = command(run, tmp_path, None, False, train_flags(device="cuda:1"))
    assert cmd[cmd.index("--device") + 1] == "cuda:1"
