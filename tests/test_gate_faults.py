"""Gate files under fault (issue 27): every bad case or bound is an error naming the file
before anything is evaluated; nothing passes because a value was ignored."""

from __future__ import annotations

import json

import pytest

from trajbench.bench.gates import GateError, load_bounds, load_cases

CASE = {"model": "constant_velocity", "weights": "none", "scene": "hotel",
        "expected": {"ade": 1.0, "fde": 2.0}}  # fmt: skip


def gate_file(tmp_path, doc):
    path = tmp_path / "metric_gate.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


@pytest.mark.parametrize(
    "change, message",
    [
        ({"cases": [5]}, r"case 0 is a int; expected an object"),
        ({"expected": None}, r"case 0 .*expected is null; expected an object of metric"),
        ({"k": 0}, r"case 0 .*k is 0; expected a whole number >= 1"),
        ({"k": -2}, r"case 0 .*k is -2; expected a whole number >= 1"),
        ({"k": "20"}, r"case 0 .*k is '20'; expected a whole number >= 1"),
        ({"k": 10**12}, r"case 0 .*k 1000000000000 needs at least"),
        ({"seed": -1}, r"case 0 .*seed is -1; expected a whole number >= 0"),
        ({"options": [1]}, r"case 0 .*options is a list; expected an object"),
        ({"metric_options": {"kde_sample": 5}}, r"case 0 .*unknown metric option 'kde_sample'"),
        ({"metric_options": 3}, r"case 0 .*metric_options must map"),
        ({"tolerance": "0.1"}, r"case 0 .*tolerance is '0.1'; expected a finite number >= 0"),
        ({"tolerance": {"ade": -1}}, r"case 0 .*tolerance ade is -1; expected a finite number"),
        ({"metrics": "ade"}, r"case 0 .*metrics is 'ade'; expected a list of metric names"),
        ({"metrics": ["adee"]}, r"case 0 .*unknown metric 'adee'"),
        ({"scene": "eht"}, r"case 0 .*scene is 'eht'; expected one of eth"),
        ({"model": 5}, r"case 0 .*model is 5; expected a model name"),
        ({"weights": 5}, r"case 0 .*weights is 5; expected a string or null"),
        ({"split": "train"}, r"case 0 .*split is 'train'; expected test or val"),
        ({"expected": {"ade": "1"}}, r"expected ade is '1'; expected a finite number"),
        ({"file_tolerance": "x"}, r"metric_gate.json: tolerance is 'x'; expected a finite"),
    ],
)
def test_a_bad_case_is_named_with_its_file(tmp_path, change, message):
    change = dict(change)
    if "cases" in change:
        doc = {"cases": change["cases"]}
    elif "file_tolerance" in change:
        doc = {"tolerance": change["file_tolerance"], "cases": [CASE]}
    else:
        doc = {"cases": [{**CASE, **change}]}
    with pytest.raises(GateError, match=message) as e:
        load_cases(gate_file(tmp_path, doc))
    assert "metric_gate.json" in str(e.value)


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"batched_speedup": {"min": 4', r"timing_bounds.json: not a gate file"),
        ("[1]", r"timing_bounds.json: expected an object of gate name -> bounds"),
        ('{"batched_speedup": {"min": "4"}}', r"batched_speedup min is '4'; expected a finite"),
        ('{"batched_speedup": 4}', r"batched_speedup is 4; expected an object"),
        ('{"batched_speedup": {"mn": 4}}', r"batched_speedup: unknown key\(s\) mn"),
        ('{"batched_speedup": {"min": 5, "max": 4}}', r"batched_speedup: min 5 is above max 4"),
        ('{"x": {"model": "a", "reference": "b", "windows": 0}}', r"x windows is 0; expected a"),
        ('{"x": {"model": "a", "reference": "b", "options": []}}', r"x options is a list"),
        ('{"x": {"max": 2}}', r"'x' is neither a built-in ratio"),
        ("\xff", r"timing_bounds.json: not a gate file"),
    ],
)
def test_a_bad_timing_file_is_named(tmp_path, text, message):
    path = tmp_path / "timing_bounds.json"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(GateError, match=message):
        load_bounds(path)


def test_the_committed_gate_files_load():
    from pathlib import Path

    gates = Path(__file__).resolve().parents[1] / "reports" / "gates"
    assert load_cases(gates / "metric_gate.json")[0]
    assert set(load_bounds(gates / "timing_bounds.json")) == {
        "cvae_over_stgcnn_latency",
        "batched_speedup",
    }
