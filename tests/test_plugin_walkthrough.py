"""docs/plugins.md, end to end, with the external package tests/plugin_pkg.

CI installs it (`pip install -e tests/plugin_pkg`, .ci/run); without it these tests
skip. Every step runs the real command line on small synthetic scenes.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from synthetic_root import synthetic_root

import trajbench
from trajbench.cli.cli import main as cli_main

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("trajbench_example_plugin") is None,
    reason="the example plugin is not installed: pip install -e tests/plugin_pkg",
)

# what "another program" does with the exported windows: numpy and json only
EXTERNAL_PROGRAM = textwrap.dedent(
    """
    import json, sys
    import numpy as np

    doc = json.load(open(sys.argv[1]))
    arrays = {}
    for w in doc["windows"]:
        obs = np.asarray(w["obs"])                  # (8, V, 2)
        vel = obs[-1] - obs[-2]                     # constant velocity
        steps = np.arange(1, doc["pred_len"] + 1)[:, None, None]
        fut = obs[-1] + steps * vel                 # (12, V, 2)
        arrays["samples/" + w["id"]] = np.repeat(fut[None], 20, axis=0)
        v = obs.shape[1]
        arrays["mu/" + w["id"]] = np.repeat(vel[None, None], doc["pred_len"], axis=1)
        arrays["sigma/" + w["id"]] = np.full((1, doc["pred_len"], v, 2), 0.1)
        arrays["rho/" + w["id"]] = np.zeros((1, doc["pred_len"], v))
    np.savez(sys.argv[2], **arrays)
    """
)


SPEC = """
[[row]]
name = "example_drift"
model = "example_drift"
scenes = ["eth"]
tables = ["table1_compare"]

[[row]]
name = "example_mlp"
model = "example_mlp"
label = "Tiny MLP (plugin)"
options = {{hidden = 32}}
tables = ["table1_compare", "probabilistic"]
[row.train]
scenes = ["eth"]
config = {{epochs = 2, batch_size = 4}}

[[row]]
name = "external"
predictions = "{preds}"
tables = ["table1_compare"]
"""


@pytest.fixture
def root(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    return synthetic_root(tmp_path / "data")


def run(*args: str) -> int:
    return cli_main([str(a) for a in args])


def test_walkthrough(root: Path, tmp_path: Path, capsys):
    data = ["--data-root", str(root)]
    # 1. installed: listed with its distribution and version
    assert run("list") == 0
    out = capsys.readouterr().out
    assert "example_mlp" in out and "trajbench-example-plugin 0.3.1" in out

    # 2. evaluated, every metric, from the command line and from Python
    res = tmp_path / "results"
    args = ["eval", "--model", "example_drift", "--scenes", "eth,hotel", "--metrics", "all"]
    assert run(*args, *data, "--no-progress", "--output", res / "drift.json") == 0
    drift = json.loads((res / "drift.json").read_text())
    assert drift["provenance"]["model_source"]["version"] == "0.3.1"
    assert drift["scenes"][0]["metrics"]["nll"] is None  # sample-only: no analytic NLL
    frame = trajbench.evaluate("example_drift", scenes="eth", data_root=root, noise=0.2).to_frame()
    assert set(frame.metric) == {"ade", "fde", "ade_joint", "fde_joint"}

    # 3. trained with a non-default option, evaluated without repeating it
    run_dir = tmp_path / "runs" / "mlp"
    train = ["train", "--model", "example_mlp", "--scene", "eth", "--epochs", "2"]
    train += ["--set", "model_kwargs={hidden=32}", "--set", "batch_size=4", "--no-progress"]
    assert run(*train, *data, "--out", run_dir, "--threads", "1") == 0
    args = ["eval", "--model", "example_mlp", "--weights", run_dir / "best", "--scenes", "eth"]
    assert run(*args, "--metrics", "all", *data, "--no-progress", "--output", res / "mlp.json") == 0
    mlp = json.loads((res / "mlp.json").read_text())
    assert mlp["scenes"][0]["metrics"]["nll"] is not None
    args = ["compare", "example_mlp", "constant_velocity", "--weights-a", run_dir / "best"]
    assert run(*args, "--scenes", "eth", "--bootstrap", "50", *data, "--no-progress") == 0

    # 4. gated: a case without expected values names --update; then it passes
    gates = tmp_path / "gates"
    gates.mkdir()
    case = {"model": "example_mlp", "weights": str(run_dir / "best"), "scene": "eth",
            "metrics": ["ade", "fde", "nll"], "tolerance": {"nll": 0.01}}  # fmt: skip
    (gates / "metric_gate.json").write_text(json.dumps({"tolerance": 1e-4, "cases": [case]}))
    latency = {"model": "example_mlp", "weights": str(run_dir / "best"), "scene": "eth",
               "reference": "constant_velocity", "repeats": 5, "max": 1e4}  # fmt: skip
    (gates / "timing_bounds.json").write_text(json.dumps({"mlp_over_cv": latency}))
    assert run("check", "--gates", gates, *data) == 2
    assert "--update" in capsys.readouterr().err
    assert run("check", "--gates", gates, *data, "--update") == 0
    capsys.readouterr()
    assert run("check", "--gates", gates, *data) == 0
    assert "4 passed, 0 failed" in capsys.readouterr().out
    stored = json.loads((gates / "metric_gate.json").read_text())["cases"][0]
    assert set(stored["expected"]) == {"ade", "fde", "nll"}

    # 5. predictions from another program, scored like any model
    exported = tmp_path / "windows"
    assert run("export-windows", "--scene", "eth", "--split", "test", "--out", exported, *data) == 0
    windows = json.loads((exported / "eth.windows.json").read_text())
    assert all(len(w["obs"]) == 8 for w in windows["windows"])  # observed frames only
    preds = tmp_path / "preds"
    preds.mkdir()
    (preds / "meta.json").write_text(json.dumps({"name": "external_cv", "version": "2.0"}))
    program = tmp_path / "external.py"
    program.write_text(EXTERNAL_PROGRAM)
    subprocess.run(
        [sys.executable, program, exported / "eth.windows.json", preds / "eth.npz"], check=True
    )
    args = ["eval", "--predictions", preds, "--metrics", "all", *data, "--no-progress"]
    assert run(*args, "--output", res / "external.json") == 0
    ext = json.loads((res / "external.json").read_text())
    assert ext["model"] == "external_cv" and ext["provenance"]["model_source"]["version"] == "2.0"
    # the file's constant velocity equals the built-in one (up to the export's rounding)
    cv = trajbench.evaluate("constant_velocity", scenes="eth", data_root=root)
    for m in ("ade", "fde"):
        assert ext["scenes"][0]["metrics"][m] == pytest.approx(cv.scenes[0].metrics[m], abs=1e-4)
    assert ext["scenes"][0]["metrics"]["nll"] is not None  # the file's Gaussians are scored

    # 6. entered in a spec, trained by the campaign and shown in Table I by `paper --spec`
    spec_file = tmp_path / "bench.toml"
    spec_file.write_text(SPEC.format(preds=preds))
    reports = tmp_path / "reports"
    spec = ["--spec", spec_file, "--reports", reports]
    assert run("campaign", "run", *spec, *data, "--jobs", "1") == 0
    assert (reports / "runs" / "example_mlp" / "eth" / "seed0" / "best" / "weights.pt").is_file()
    assert (
        run("paper", *spec, *data, "--recompute", "--only", "results,tables", "--no-progress") == 0
    )
    assert "unplanned" not in capsys.readouterr().err
    table = (reports / "tables" / "table1_compare.md").read_text()
    assert "Tiny MLP (plugin) [config differs: batch_size=4, epochs=2], trained (1 seed)" in table
    assert "external_cv" in table and "constant velocity + random-walk noise" in table
    prob = (reports / "tables" / "probabilistic.md").read_text()
    assert "Tiny MLP (plugin)" in prob and "external_cv" not in prob

    # 7. as a pandas table, with provenance
    df = trajbench.load_results(res)
    table = df[df.metric.isin(["ade", "fde"])].pivot_table(
        index="model", columns=["scene", "metric"], values="value"
    )
    assert {"example_drift", "example_mlp", "external_cv"} <= set(table.index)
    assert set(df[df.model == "example_mlp"].model_version) == {"0.3.1"}
