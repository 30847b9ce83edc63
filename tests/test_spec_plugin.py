"""A plugin row gets every kind of job by spec keys alone (issue 25): a paired bootstrap
against Social-STGCNN (``[[paired]]``) and a spread-matched variant (``spread_matched``),
both in the tables, with no model name in ``trajbench.paper``.

Uses the external package tests/plugin_pkg (``pip install -e tests/plugin_pkg``, as
tests/test_plugin_walkthrough.py); on small synthetic scenes.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from synthetic_root import synthetic_root

from trajbench.cli.cli import main
from trajbench.models.checkpoint import save_checkpoint
from trajbench.models.registry import create_model

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("trajbench_example_plugin") is None,
    reason="the example plugin is not installed: pip install -e tests/plugin_pkg",
)

SPEC = """
[[row]]
name = "social_stgcnn"
model = "social_stgcnn"
label = "Social-STGCNN"
tables = ["table1_compare"]
[row.train]
scenes = ["eth"]

[[row]]
name = "drift"
model = "example_drift"
label = "Drift (plugin)"
scenes = ["eth"]
tables = ["table1_compare"]
spread_matched = {grid = [0.5, 1.0, 2.0], criterion = "fde"}

[[paired]]
a = "drift"
b = "social_stgcnn"
metrics = ["ade", "fde"]
bootstrap = 50
"""


def test_a_plugin_row_gets_a_paired_bootstrap_and_a_spread_matched_variant(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    data = synthetic_root(tmp_path / "data")
    reports = tmp_path / "reports"
    torch.manual_seed(0)
    net = create_model("social_stgcnn")  # a finished run: best/ without a last/ state
    best = reports / "runs" / "social_stgcnn" / "eth" / "seed0" / "best"
    save_checkpoint(best, net.state_dict(), {"model_config": {}})
    spec = tmp_path / "plugin.toml"
    spec.write_text(SPEC)
    args = ["paper", "--spec", str(spec), "--reports", str(reports), "--data-root", str(data),
            "--protocols", "eth_ucy", "--metrics", "ade,fde", "--no-progress"]  # fmt: skip

    assert main([*args, "--dry-run"]) == 0
    planned = {ln.split(":")[0] for ln in capsys.readouterr().out.splitlines() if ": " in ln}
    assert planned == {
        "eth_ucy/social_stgcnn.seed0",
        "eth_ucy/drift",
        "spread_matched/drift",
        "paired/drift_vs_social_stgcnn.seed0",
    }

    assert main([*args, "--recompute", "--only", "results,tables"]) == 0
    assert "4 run, 0 already current, 0 failed" in capsys.readouterr().out
    results = reports / "results"
    doc = json.loads((results / "paired" / "drift_vs_social_stgcnn.seed0.json").read_text())
    assert (doc["config"]["model_a"], doc["config"]["model_b"]) == (
        "example_drift",
        "social_stgcnn",
    )
    assert doc["config"]["checkpoint_sha256"]["a"] == {}  # the plugin has no weights
    assert list(doc["config"]["checkpoint_sha256"]["b"]) == ["eth"]
    assert doc["config"]["bootstrap"] == 50
    spread = json.loads((results / "spread_matched" / "drift.json").read_text())
    chosen = spread["config"]["temperature"]
    assert chosen["option"] == "noise_scale" and set(chosen["chosen"]) == {"eth"}

    tables = reports / "tables"
    paired = (tables / "paired_bootstrap.md").read_text("utf-8")
    (pair,) = [ln for ln in paired.splitlines() if ln.startswith("| Drift")]
    assert [c.strip() for c in pair.split("|")[1:4]] == [
        "Drift (plugin) - Social-STGCNN",
        "ETH",
        "0",
    ]
    sampling = (tables / "sampling.md").read_text("utf-8").splitlines()
    rows = [ln.split("|")[1].strip() for ln in sampling if ln.startswith("| ")]
    assert [r for r in rows if r and r != "Model"] == ["Drift (plugin)"]  # the variant's row only
    spread_row = next(ln for ln in sampling if "spread-matched" in ln and ln.startswith("|"))
    assert "— " not in spread_row.split("|")[3]  # ETH has a spread-matched value
    table1 = (tables / "table1_compare.md").read_text("utf-8")
    assert "Drift (plugin)" in table1 and "Social-STGCNN, trained (1 seed)" in table1

    # a second recompute finds every result current, the paired one and the variant too
    assert main([*args, "--recompute", "--only", "results"]) == 0
    assert "0 run, 4 already current, 0 failed" in capsys.readouterr().out
    torch.manual_seed(0)
