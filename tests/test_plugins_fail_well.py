"""Plugins that fail well: broken entry points, name clashes, option typos, checkpoints."""

from __future__ import annotations

import sys
import textwrap

import pytest
import torch
from helpers import random_windows

from trajbench.bench.provenance import provenance
from trajbench.cli.cli import main as cli_main
from trajbench.models.base import ModelMeta, Prediction, to_absolute
from trajbench.models.checkpoint import save_checkpoint
from trajbench.models.registry import (
    PluginWarning,
    create_model,
    list_models,
    model_source,
    reset_registry_cache,
)
from trajbench.protocols.evaluate import evaluate_windows

PLUGIN = """
import torch
from torch import nn
from trajbench.models.base import ModelMeta, Prediction, to_absolute

class Lin(nn.Module):
    def __init__(self, hidden=8):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2, hidden), nn.Linear(hidden, 2))
        self.meta = ModelMeta(name="fw_lin", description="linear", trainable=True)

    def predict(self, batch, *, num_samples, generator):
        disp = self.net(batch.obs_rel[:, -1])[None, :, None].expand(
            num_samples, -1, batch.pred_len, -1, -1)
        return Prediction(samples=to_absolute(disp, batch.last_obs))

class Cfg:
    def __init__(self, width=1):
        self.meta = ModelMeta(name="fw_kw", description="kwargs factory")

def make_lin(hidden=8):
    return Lin(hidden)

def make_kw(**options):
    return Cfg(**options)
"""


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """An installed distribution with a good, a broken and a clashing entry point."""
    (tmp_path / "fwplug.py").write_text(textwrap.dedent(PLUGIN))
    (tmp_path / "fwbroken.py").write_text("import no_such_module_anywhere\n")
    info = tmp_path / "fwplug-1.2.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fwplug\nVersion: 1.2.3\n")
    (info / "entry_points.txt").write_text(
        "[trajbench.models]\nfw_lin = fwplug:make_lin\nfw_kw = fwplug:make_kw\n"
        "fw_broken = fwbroken:make\nsocial_stgcnn = fwplug:make_lin\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    reset_registry_cache()
    yield tmp_path
    for mod in ("fwplug", "fwbroken"):
        sys.modules.pop(mod, None)
    monkeypatch.undo()
    reset_registry_cache()


def test_broken_plugin_and_clash_are_warnings_and_the_rest_lists(plugins, capsys):
    with pytest.warns(PluginWarning) as record:
        names = list_models()
    messages = " | ".join(str(w.message) for w in record)
    assert "fw_broken = fwbroken:make" in messages and "no_such_module_anywhere" in messages
    assert "fwplug 1.2.3" in messages
    assert "named like the built-in model 'social_stgcnn'" in messages
    assert "fw_lin" in names and "social_stgcnn" in names and "fw_broken" not in names
    with pytest.raises(KeyError, match="could not be loaded.*no_such_module_anywhere"):
        create_model("fw_broken")
    assert create_model("social_stgcnn").__class__.__name__ == "SocialSTGCNN"  # the built-in
    reset_registry_cache()
    assert cli_main(["list"]) == 0
    out, err = capsys.readouterr()
    assert "fw_lin" in out and "not loaded" in out and "trajbench: warning:" in err


def test_plugin_option_typos_get_the_builtin_message(plugins):
    with pytest.warns(PluginWarning):
        list_models()
    with pytest.raises(ValueError, match="model 'fw_lin' takes no option hiden; it takes: hidden"):
        create_model("fw_lin", hiden=3)
    with pytest.raises(ValueError, match="model 'fw_kw'.*unexpected keyword argument 'wdth'"):
        create_model("fw_kw", wdth=3)


def test_checkpoint_applies_stored_model_kwargs(plugins, tmp_path):
    with pytest.warns(PluginWarning):
        trained = create_model("fw_lin", hidden=32)
    ckpt = save_checkpoint(
        tmp_path / "ckpt", trained.state_dict(), {"config": {"model_kwargs": {"hidden": 32}}}
    )
    model = create_model("fw_lin", weights=str(ckpt))  # factory takes no weights: generic load
    assert model.net[0].out_features == 32 and not model.training
    for a, b in zip(model.state_dict().values(), trained.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    windows = random_windows([2, 3])
    ev = evaluate_windows(model, windows, metrics=["ade"], k=2)
    assert ev.values["ade"] > 0
    # without meta.json the options are unknown: a clear message, not a size-mismatch trace
    (ckpt / "meta.json").unlink()
    with pytest.raises(ValueError, match="does not fit model 'fw_lin'.*--model-option"):
        create_model("fw_lin", weights=str(ckpt))


def test_builtin_checkpoint_with_stored_options(tmp_path):
    trained = create_model("social_stgcnn", n_txpcnn=3)
    meta = {"config": {"model_kwargs": {"n_txpcnn": 3}}}
    ckpt = save_checkpoint(tmp_path / "c", trained.state_dict(), meta)
    assert create_model("social_stgcnn", weights=str(ckpt)).n_txpcnn == 3


def test_provenance_records_the_plugin_distribution(plugins):
    with pytest.warns(PluginWarning):
        list_models()
    src = model_source("fw_lin")
    assert src["distribution"] == "fwplug" and src["version"] == "1.2.3"
    prov = provenance(config={"model": "fw_lin"}, data_sha256={}, seeds=[0])
    assert prov["model_source"]["version"] == "1.2.3"
    assert model_source("social_stgcnn")["distribution"] == "trajbench"


def test_a_model_object_is_no_name():
    class Obj:
        meta = ModelMeta(name="obj", description="")

        def predict(self, batch, *, num_samples, generator):
            disp = torch.zeros(num_samples, *batch.fut.shape)
            return Prediction(samples=to_absolute(disp, batch.last_obs))

    with pytest.raises(TypeError, match="pass it to trajbench.evaluate"):
        create_model(Obj())


# -- plugins that would take everything down (issue 27) -------------------------------


def _dist(root, name, version, entry_points):
    info = root / f"{name}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text("[trajbench.models]\n" + entry_points)


@pytest.fixture
def hostile(tmp_path, monkeypatch):
    """A factory returning None, a module running argparse at import, and one name that
    two distributions both install (each in its own folder on the path)."""
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "hostile_none.py").write_text("def make(**kw):\n    return None\n")
    (a / "hostile_exit.py").write_text(
        "import argparse\nargparse.ArgumentParser().parse_args(['--x'])\n"
    )  # noqa: E501
    (a / "twin_a.py").write_text(PLUGIN.replace("fw_lin", "twin"))
    (b / "twin_b.py").write_text(PLUGIN.replace("fw_lin", "twin"))
    _dist(a, "hostile", "1.0", "h_none = hostile_none:make\nh_exit = hostile_exit:make\n"
                                "twin = twin_a:make_lin\n")  # fmt: skip
    _dist(b, "twinb", "2.0", "twin = twin_b:make_lin\n")
    monkeypatch.syspath_prepend(str(b))
    monkeypatch.syspath_prepend(str(a))
    reset_registry_cache()
    yield tmp_path
    for mod in ("hostile_none", "hostile_exit", "twin_a", "twin_b"):
        sys.modules.pop(mod, None)
    monkeypatch.undo()
    reset_registry_cache()


def test_hostile_plugins_are_warnings_and_every_other_model_works(hostile, tmp_path, capsys):
    from synthetic_root import synthetic_root

    with pytest.warns(PluginWarning) as record:
        names = list_models()
    said = " | ".join(str(w.message) for w in record)
    assert "h_exit = hostile_exit:make" in said and "SystemExit" in said
    assert "'twin' is installed by two distributions" in said and "twinb 2.0" in said
    assert "twin" not in names and "h_exit" not in names and "constant_velocity" in names
    with pytest.raises(ValueError, match=r"model 'h_none': its factory returned None"):
        create_model("h_none")
    with pytest.raises(KeyError, match="installed by two distributions"):
        create_model("twin")
    assert cli_main(["list"]) == 0
    out = capsys.readouterr().out
    assert "constant_velocity" in out and "h_none" in out and "returned None" in out
    root = synthetic_root(tmp_path / "data", scenes=("eth",))
    args = ["eval", "--model", "constant_velocity", "--scenes", "eth", "--data-root", str(root),
            "--no-progress"]  # fmt: skip
    assert cli_main(args) == 0
