"""Predictions from files: exported windows in, any program's predictions scored."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic_root import synthetic_root

from trajbench.cli.cli import main as cli_main
from trajbench.datasets.export import window_id
from trajbench.datasets.scenes import load_split
from trajbench.models.file_predictions import FilePredictions, PredictionFileError
from trajbench.models.registry import create_model
from trajbench.protocols.evaluate import evaluate_windows


@pytest.fixture
def setup(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = synthetic_root(tmp_path / "data")
    windows = load_split(root, "eth", "test")
    return root, windows, tmp_path / "preds"


def cv_arrays(windows, k=3, gaussian=False):
    """Constant-velocity predictions, computed from the windows' observed frames."""
    out = {}
    for w in windows:
        obs = w.obs.double().numpy()
        fut = obs[-1] + np.arange(1, 13)[:, None, None] * (obs[-1] - obs[-2])
        out[f"samples/{window_id(w)}"] = np.repeat(fut[None], k, 0)
        if gaussian:
            v = w.num_agents
            out[f"mu/{window_id(w)}"] = np.zeros((1, 12, v, 2))
            out[f"sigma/{window_id(w)}"] = np.ones((1, 12, v, 2))
            out[f"rho/{window_id(w)}"] = np.zeros((1, 12, v))
    return out


def write(folder, arrays, scene="eth"):
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / f"{scene}.npz", **arrays)


def test_file_constant_velocity_equals_the_builtin_one(setup):
    _, windows, preds = setup
    write(preds, cv_arrays(windows))
    model = FilePredictions(preds, {"eth": windows})
    got = evaluate_windows(model, windows, metrics=["ade", "fde"], k=3, batch_size=4)
    want = evaluate_windows(create_model("constant_velocity"), windows, metrics=["ade", "fde"])
    for m in ("ade", "fde"):
        assert got.values[m] == pytest.approx(want.values[m], rel=1e-6)


def test_jsonl_is_read_like_npz(setup):
    _, windows, preds = setup
    preds.mkdir()
    records: dict[str, dict] = {}
    for key, arr in cv_arrays(windows, gaussian=True).items():
        field, _, wid = key.partition("/")
        records.setdefault(wid, {"id": wid})[field] = arr.tolist()
    lines = [json.dumps(r) for r in records.values()]
    (preds / "eth.jsonl").write_text("\n".join(lines) + "\n")
    model = FilePredictions(preds, {"eth": windows})
    assert model.meta.has_gaussian
    ev = evaluate_windows(model, windows, metrics=["ade", "nll"], k=3)
    assert ev.values["nll"] is not None
    (preds / "eth.jsonl").write_text(lines[0] + "\n" + lines[0] + "\n")
    with pytest.raises(PredictionFileError, match="eth.jsonl:2: window .* appears twice"):
        FilePredictions(preds, {"eth": windows})


@pytest.mark.parametrize(
    "damage, message",
    [
        ("drop", r"1 window\(s\) missing: 'eth_ucy/eth/test/eth_test.txt:"),
        ("extra", r"1 id\(s\) that are no window of the split: 'eth_ucy/eth/test/x.txt:0'"),
        ("shape", r"samples have shape \(3, 12, 5, 2\), expected \(S, 12, 6, 2\)"),
        ("half_gaussian", "has mu but a Gaussian needs all of mu, sigma, rho"),
        ("bad_sigma", "sigma must be > 0"),
        ("bad_key", "is not named '<field>/<window id>'"),
    ],
)
def test_bad_files_are_named(setup, damage, message):
    _, windows, preds = setup
    arrays = cv_arrays(windows, gaussian=damage == "bad_sigma")
    first = window_id(windows[0])
    if damage == "drop":
        del arrays[f"samples/{first}"]
    elif damage == "extra":
        arrays["samples/eth_ucy/eth/test/x.txt:0"] = np.zeros((3, 12, 1, 2))
    elif damage == "shape":
        arrays[f"samples/{first}"] = arrays[f"samples/{first}"][:, :, :-1]
    elif damage == "half_gaussian":
        arrays[f"mu/{first}"] = np.zeros((1, 12, windows[0].num_agents, 2))
    elif damage == "bad_sigma":
        arrays[f"sigma/{first}"] = -arrays[f"sigma/{first}"]
    elif damage == "bad_key":
        arrays["junk"] = np.zeros(1)
    write(preds, arrays)
    with pytest.raises(PredictionFileError, match=message) as e:
        FilePredictions(preds, {"eth": windows})
    assert "eth.npz" in str(e.value)


def test_cli_exports_and_scores(setup, capsys):
    root, windows, preds = setup
    out = preds.parent / "exported"
    export = ["export-windows", "--scene", "eth", "--out", str(out), "--data-root", str(root)]
    assert cli_main(export) == 0
    doc = json.loads((out / "eth.windows.json").read_text())
    assert [w["id"] for w in doc["windows"]] == [window_id(w) for w in windows]
    assert np.allclose(doc["windows"][0]["obs"], windows[0].obs.numpy(), atol=1e-6)
    write(preds, cv_arrays(windows, k=20))
    args = ["eval", "--predictions", str(preds), "--data-root", str(root), "--no-progress"]
    assert cli_main(args) == 0
    assert "predictions from" in capsys.readouterr().out
    assert cli_main([*args, "--k", "50"]) == 2
    assert "50 samples per window are needed but the files hold 20" in capsys.readouterr().err
    assert cli_main([*args, "--scenes", "hotel"]) == 2
    assert "no predictions for scene 'hotel'" in capsys.readouterr().err


def twin_windows(windows):
    """Two windows with the same observation and different futures (as HOTEL's standing
    crowds give): a file's answers must be matched by window id, not by what was seen."""
    from dataclasses import replace

    w = windows[0]
    pos = w.positions.clone()
    pos[w.obs_len :] += 3.0
    twin = replace(w, positions=pos, start_frame=w.start_frame + 10_000, displacements=None)
    return [w, twin]


def test_windows_with_equal_observations_get_their_own_answers(setup):
    _, windows, preds = setup
    pair = twin_windows(windows)
    arrays = {f"samples/{window_id(w)}": w.fut.double().numpy()[None] for w in pair}
    write(preds, arrays)
    model = FilePredictions(preds, {"eth": pair})
    ev = evaluate_windows(model, pair, metrics=["ade"], k=1)
    assert ev.values["ade"] == pytest.approx(0.0, abs=1e-6)
    arrays[f"samples/{window_id(pair[1])}"] += 50.0
    write(preds, arrays)
    ev = evaluate_windows(FilePredictions(preds, {"eth": pair}), pair, metrics=["ade"], k=1)
    assert ev.values["ade"] == pytest.approx(50 * 2**0.5 / 2, rel=1e-5)


def _bomb(path, wid, shape):
    """An .npz whose one member declares ``shape`` (float64) but holds no data: its
    header alone says how much a reader would allocate."""
    import zipfile

    header = np.lib.format.header_data_from_array_1_0(np.zeros((1,)))
    header["shape"] = shape
    with zipfile.ZipFile(path, "w") as z, z.open(f"samples/{wid}.npy", "w") as f:
        np.lib.format.write_array_header_1_0(f, header)


@pytest.mark.parametrize(
    "damage, message",
    [
        ("empty_npz", r"eth\.npz: not a readable prediction file"),
        ("truncated_npz", r"eth\.npz: not a readable prediction file"),
        ("object_array", r"has dtype object; expected numbers"),
        ("nan_mu", r"mu holds NaN or infinite values"),
        ("inf_sigma", r"sigma must be > 0 and finite"),
        ("nan_samples", r"samples hold NaN or infinite positions"),
        ("bomb", r"samples declares 50000000 along its first axis; expected at most 10000"),
        ("both", r"both eth\.npz and eth\.jsonl hold predictions"),
        ("huge_int", r"eth\.jsonl:1: expected a JSON object .*holding numbers"),
        ("jsonl_list", r"eth\.jsonl:1: expected a JSON object"),
        ("jsonl_not_utf8", r"eth\.jsonl: not UTF-8"),
        ("meta_list", r"meta\.json: holds a list; expected a JSON object"),
        ("meta_cut", r"meta\.json: not readable JSON"),
        ("meta_number", r"meta\.json: name must be text"),
    ],
)
def test_damaged_prediction_files_are_one_line_errors(setup, damage, message):
    _, windows, preds = setup
    arrays = cv_arrays(windows, gaussian=True)
    first = window_id(windows[0])
    path = preds / "eth.npz"
    preds.mkdir()
    if damage in ("nan_mu", "inf_sigma", "nan_samples"):
        field = {"nan_mu": "mu", "inf_sigma": "sigma", "nan_samples": "samples"}[damage]
        arrays[f"{field}/{first}"][0, 3, 0, 0] = np.nan if "nan" in damage else np.inf
    if damage == "object_array":
        with pytest.raises(PredictionFileError, match=message):
            np.savez(path, **{**arrays, f"samples/{first}": np.array([None, 1], dtype=object)})
            FilePredictions(preds, {"eth": windows})
        return
    write(preds, arrays)
    if damage == "empty_npz":
        path.write_bytes(b"")
    elif damage == "truncated_npz":
        path.write_bytes(path.read_bytes()[:300])
    elif damage == "bomb":
        _bomb(path, first, (50_000_000, 12, windows[0].num_agents, 2))
    elif damage in ("both", "huge_int", "jsonl_list", "jsonl_not_utf8"):
        if damage != "both":
            path.unlink()
        line = {"huge_int": '{"id": "x", "samples": [1' + "0" * 400 + "]}",
                "jsonl_list": "[1, 2]", "both": "{}", "jsonl_not_utf8": ""}[damage]  # fmt: skip
        (preds / "eth.jsonl").write_bytes(line.encode() + (b"\xff" if "utf8" in damage else b""))
    elif damage.startswith("meta"):
        text = {"meta_list": "[1]", "meta_cut": '{"name": "x', "meta_number": '{"name": 5}'}
        (preds / "meta.json").write_text(text[damage])
    with pytest.raises(PredictionFileError, match=message):
        FilePredictions(preds, {"eth": windows})
