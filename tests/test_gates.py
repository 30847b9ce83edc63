import os
from pathlib import Path

import pytest
import torch

from trajbench.bench.gates import (
    GateResult,
    load_cases,
    metric_gate,
    timing_gate,
)
from trajbench.bench.weights import resolve_weights
from trajbench.models.registry import create_model

ROOT = Path(__file__).resolve().parents[1]
GATES = ROOT / "reports" / "gates" / "metric_gate.json"
DATA = Path(os.environ.get("TRAJBENCH_DATA", ROOT.parent / "shared" / "data"))
needs_data = pytest.mark.skipif(not (DATA / "eth_ucy").is_dir(), reason="needs ETH/UCY data")


def _first_case():
    cases, tol = load_cases(GATES)
    case = next(c for c in cases if c.model == "social_stgcnn")
    return case, tol


@pytest.mark.data
@needs_data
def test_metric_gate_passes_on_committed_checkpoint():
    case, tol = _first_case()
    results = metric_gate([case], tol, DATA)
    assert all(r.passed for r in results), results


@pytest.mark.data
@needs_data
def test_metric_gate_fails_on_a_broken_checkpoint():
    case, tol = _first_case()
    model = create_model(case.model, weights=resolve_weights(case.weights, case.scene, DATA))
    with torch.no_grad():
        model.tpcnn_ouput.bias[0] += 0.5  # a shifted mean x-displacement
    results = metric_gate([case], tol, DATA, models={f"{case.model}:{case.scene}": model})
    assert not all(r.passed for r in results)


def test_timing_gate_bounds():
    bounds = {"ratio": {"max": 3.0}, "speedup": {"min": 5.0}}
    res = timing_gate({"ratio": 2.0, "speedup": 4.0}, bounds)
    assert [r.passed for r in res] == [True, False]
    assert isinstance(res[0], GateResult)


def test_case_files_are_checked_and_tolerances_per_case(tmp_path):
    from trajbench.bench.gates import GateError, MetricCase, save_cases, tolerance_for

    path = tmp_path / "metric_gate.json"
    path.write_text('{"tolerance": 0.002, "cases": [{"model": "m", "scene": "eth", "tol": 1}]}')
    with pytest.raises(GateError, match="case 0: unknown key\\(s\\) tol; a case takes"):
        load_cases(path)
    case = MetricCase("m", None, "eth", metrics=["ade", "nll"], tolerance={"nll": 0.05})
    assert tolerance_for(case, "nll", 0.002) == 0.05
    assert tolerance_for(case, "ade", 0.002) == 0.002
    assert tolerance_for(MetricCase("m", None, "eth", tolerance=0.1), "ade", 0.002) == 0.1
    with pytest.raises(GateError, match="no expected value for ade, nll.*--update"):
        metric_gate([case], 0.002, tmp_path, gate_file=path)
    save_cases(path, [MetricCase("m", "none", "eth", expected={"ade": 1.0})], 0.002)
    assert load_cases(path)[0][0].expected == {"ade": 1.0}
    assert "options" not in path.read_text()  # defaults stay out of the file
