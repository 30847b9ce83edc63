"""Fuzzing the newer input files (issue 27): benchmark specs, gate files, prediction files.

Each file is drawn as a valid one, then mutated (a value replaced by any JSON/TOML value,
a key dropped or added, the bytes cut short or spoiled). Reading it must give a valid
result or raise the surface's own error (a ``ValueError``) in one line naming the file;
never another exception. A spec that loads must name only paths inside ``--reports``.
"""

from __future__ import annotations

import json
import math
import tempfile
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import random_window
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trajbench.bench.gates import GateError, load_bounds, load_cases
from trajbench.datasets.export import window_id
from trajbench.models.file_predictions import FilePredictions, PredictionFileError
from trajbench.paper.spec import SpecError, load_spec
from trajbench.protocols.evaluate import evaluate_windows

SETTINGS = settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
ODD_STRINGS = ["", "..", "../x", "/abs/path", "a/b", ".hidden", "eth", "hotel", "official",
               "constant_velocity", "table1_compare", "robot", "nope", "x" * 300, "caf\u00e9",
               "\u0000", "ade", "kde_samples"]  # fmt: skip
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 30),
    st.sampled_from([10**12, -(2**63), 2**70]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(ODD_STRINGS),
    st.text(max_size=8),
)
JSON = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.sampled_from(ODD_STRINGS[5:] + ["k", "min", "max"]), inner, max_size=3)
    ),
    max_leaves=6,
)


def one_line_naming(err: Exception, path: Path) -> None:
    text = str(err)
    assert "\n" not in text, text
    assert path.name in text, text


@st.composite
def spoiled(draw, text: bytes) -> bytes:
    """The bytes cut short, or one byte replaced by a non-UTF-8 one, or left as they are."""
    how = draw(st.sampled_from(["keep", "keep", "cut", "byte"]))
    if how == "cut":
        return text[: draw(st.integers(0, len(text)))]
    if how == "byte" and text:
        i = draw(st.integers(0, len(text) - 1))
        return text[:i] + bytes([draw(st.sampled_from([0xFF, 0xC3, 0x00, 0x80]))]) + text[i + 1 :]
    return text


@st.composite
def mutated_doc(draw, base):
    """``base`` (nested dicts and lists) with up to three values replaced, keys dropped or
    keys added, anywhere in the tree."""
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        node = doc
        while True:
            keys = list(node) if isinstance(node, dict) else list(range(len(node)))
            if not keys:
                break
            key = draw(st.sampled_from(keys))
            child = node[key]
            if isinstance(child, (dict, list)) and child and draw(st.booleans()):
                node = child
                continue
            op = draw(st.sampled_from(["replace", "replace", "drop", "add"]))
            if op == "replace":
                node[key] = draw(JSON)
            elif op == "drop" and isinstance(node, dict):
                del node[key]
            elif op == "add" and isinstance(node, dict):
                node[draw(st.sampled_from(ODD_STRINGS))] = draw(JSON)
            break
    return doc


# ---------------------------------------------------------------------------- specs


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v) if -(2**63) <= v < 2**63 else f'"{v}"'
    if isinstance(v, float):
        if math.isnan(v) or math.isinf(v):
            return "nan" if math.isnan(v) else "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if v is None:
        return '""'  # TOML has no null
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"


def toml_doc(doc) -> str:
    """A spec document as TOML: top-level scalars, then ``[[row]]`` tables (a ``row`` that
    is no list of tables is written inline)."""
    rows = doc.get("row")
    tables = isinstance(rows, list) and all(isinstance(r, dict) for r in rows)
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in doc.items()
             if not (k == "row" and tables)]  # fmt: skip
    if tables:
        for r in rows:
            lines.append("[[row]]")
            lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in r.items()]
    return "\n".join(lines) + "\n"


BASE_SPEC = {
    "reference": "paper",
    "row": [
        {"name": "mine", "model": "constant_velocity_sampled", "tables": ["table1_compare"],
         "seeds": [0, 1], "scenes": ["eth", "hotel"], "options": {"heading_std_deg": 10.0}},
        {"name": "trained", "model": "social_stgcnn", "tables": ["table1_compare", "robot"],
         "train": {"scenes": ["eth"], "seeds": [0], "config": {"epochs": 3}}},
        {"name": "files", "predictions": "preds", "tables": ["probabilistic"]},
    ],
}  # fmt: skip


@SETTINGS
@given(doc=mutated_doc(BASE_SPEC), data=st.data())
def test_any_spec_file_loads_or_is_one_line_naming_it(tmp_path, doc, data):
    path = tmp_path / "spec.toml"
    path.write_bytes(data.draw(spoiled(toml_doc(doc).encode())))
    try:
        spec = load_spec(path, check_models=True)
    except SpecError as e:
        one_line_naming(e, path)
        return
    reports = tmp_path / "reports"
    from trajbench.paper.paper_jobs import Job
    from trajbench.train.campaign import Run

    for row in spec.rows:
        for table in row.tables:
            Job(row.name, table, None, folder=None).path(reports)  # type: ignore[arg-type]
        for _, cfg in [(r, c) for r, c in spec.training_runs(reports) if r is row]:
            out = Path(cfg.out_dir).resolve()
            assert out.is_relative_to(reports.resolve()), out
            Run(row.model, cfg.scene, cfg.seed, folder=row.name).dir(reports)


# ---------------------------------------------------------------------------- gates

BASE_GATE = {
    "tolerance": {"ade": 0.002, "fde": 0.003},
    "cases": [
        {"model": "constant_velocity", "weights": "none", "scene": "hotel", "k": 20, "seed": 0,
         "expected": {"ade": 0.5, "fde": 1.0}, "metric_options": {"kde_samples": 100},
         "tolerance": 0.01, "metrics": ["ade", "fde"], "options": {}, "split": "test"},
    ],
}  # fmt: skip
BASE_BOUNDS = {
    "cvae_over_stgcnn_latency": {"max": 7.0},
    "batched_speedup": {"min": 4.0},
    "mine": {"model": "constant_velocity", "reference": "social_stgcnn", "windows": 2,
             "repeats": 5, "options": {}, "min": 0.1, "max": 3.0},
}  # fmt: skip


@SETTINGS
@given(doc=mutated_doc(BASE_GATE), data=st.data())
def test_any_metric_gate_file_loads_or_is_one_line_naming_it(tmp_path, doc, data):
    path = tmp_path / "metric_gate.json"
    path.write_bytes(data.draw(spoiled(json.dumps(doc).encode())))
    try:
        cases, tolerance = load_cases(path)
    except GateError as e:
        one_line_naming(e, path)
        return
    for case in cases:  # what the gate then reads is of the kinds it needs
        assert isinstance(case.k, int) and case.k >= 1 and isinstance(case.expected, dict)
        assert all(isinstance(m, str) for m in case.metric_names())


@SETTINGS
@given(doc=mutated_doc(BASE_BOUNDS), data=st.data())
def test_any_timing_file_loads_or_is_one_line_naming_it(tmp_path, doc, data):
    path = tmp_path / "timing_bounds.json"
    path.write_bytes(data.draw(spoiled(json.dumps(doc).encode())))
    try:
        bounds = load_bounds(path)
    except GateError as e:
        one_line_naming(e, path)
        return
    for entry in bounds.values():
        for key in ("min", "max"):
            assert key not in entry or math.isfinite(entry[key])


# ---------------------------------------------------------------------------- predictions

WINDOWS = [
    replace(random_window(n, seed), source="eth_ucy/eth/test/a.txt", start_frame=10.0 * seed)
    for seed, n in enumerate((2, 3, 2))
]
ARRAY_VALUES = st.sampled_from(
    [0.0, 1.0, -1.0, 0.5, float("nan"), float("inf"), 1e308, 3e38, 1e-300, 2.0, 1e7]
)


def good_arrays() -> dict[str, np.ndarray]:
    out = {}
    for w in WINDOWS:
        v = w.num_agents
        out[f"samples/{window_id(w)}"] = np.repeat(w.fut.double().numpy()[None], 2, 0)
        out[f"mu/{window_id(w)}"] = np.zeros((1, 12, v, 2))
        out[f"sigma/{window_id(w)}"] = np.ones((1, 12, v, 2))
        out[f"rho/{window_id(w)}"] = np.zeros((1, 12, v))
    return out


@st.composite
def mutated_arrays(draw) -> dict[str, np.ndarray]:
    arrays = good_arrays()
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(arrays)))
        op = draw(st.sampled_from(["value", "value", "shape", "drop", "rename", "dtype"]))
        a = arrays[key]
        if op == "value" and a.size:
            a = a.copy()
            index, value = draw(st.integers(0, a.size - 1)), draw(ARRAY_VALUES)
            try:  # after a dtype change numpy may not hold the value (NaN in int8)
                a.flat[index] = value
            except (ValueError, OverflowError):
                continue
        elif op == "shape":
            dims = list(a.shape)
            dims[draw(st.integers(0, len(dims) - 1))] = draw(st.integers(0, 4))
            a = np.zeros(dims)
        elif op == "drop":
            del arrays[key]
            continue
        elif op == "rename":
            del arrays[key]
            key = draw(st.sampled_from(["junk", "samples/nowhere:0", "mu/" + key, key + "x"]))
        elif op == "dtype":
            dtype = draw(st.sampled_from(["float32", "int8", "complex64", "bool", "U3"]))
            try:  # a second change may not parse: 'U3' text such as '0.0' into int8
                a = a.astype(dtype)
            except (ValueError, OverflowError):
                continue
        arrays[key] = a
    return arrays


def write_predictions(folder: Path, arrays, as_jsonl: bool) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if not as_jsonl:
        np.savez(folder / "eth.npz", **arrays)
        return folder / "eth.npz"
    records: dict[str, dict] = {}
    for key, a in arrays.items():
        field, _, wid = key.partition("/")
        rec = records.setdefault(wid, {"id": wid})
        rec[field] = a.tolist() if a.dtype.kind in "biuf" else str(a)
    path = folder / "eth.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in records.values()))
    return path


@SETTINGS
@given(arrays=mutated_arrays(), as_jsonl=st.booleans(), data=st.data())
def test_any_prediction_file_scores_or_is_one_line_naming_it(tmp_path, arrays, as_jsonl, data):
    folder = Path(tempfile.mkdtemp(dir=tmp_path)) / "preds"  # no file of an earlier example
    path = write_predictions(folder, arrays, as_jsonl)
    path.write_bytes(data.draw(spoiled(path.read_bytes())))
    if data.draw(st.booleans()):
        meta = data.draw(st.one_of(JSON, st.just({"name": "mine", "version": "1"})))
        (folder / "meta.json").write_bytes(data.draw(spoiled(json.dumps(meta).encode())))
    try:
        model = FilePredictions(folder, {"eth": WINDOWS})
    except PredictionFileError as e:
        assert "\n" not in str(e), e
        assert path.name in str(e) or "meta.json" in str(e) or str(folder) in str(e), e
        return
    ev = evaluate_windows(model, WINDOWS, metrics=["ade", "nll"], k=1)
    assert math.isfinite(ev.values["ade"]) and ev.values["ade"] >= 0
    assert ev.values["nll"] is None or math.isfinite(ev.values["nll"])


def test_an_npz_that_is_no_zip_or_lies_about_its_size_is_named(tmp_path):
    folder = tmp_path / "preds"
    folder.mkdir()
    path = folder / "eth.npz"
    wid = window_id(WINDOWS[0])
    with zipfile.ZipFile(path, "w") as z, z.open(f"samples/{wid}.npy", "w") as f:
        header = np.lib.format.header_data_from_array_1_0(np.zeros(1))
        header["shape"] = (10**9, 12, 2, 2)
        np.lib.format.write_array_header_1_0(f, header)
    with pytest.raises(PredictionFileError, match="expected at most"):
        FilePredictions(folder, {"eth": WINDOWS})
