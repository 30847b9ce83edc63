"""The probabilistic table says when a metric's cells stand on fewer training seeds than
their row (a metric with a job of its own, AMD/AMV, not yet run for every seed)."""

from __future__ import annotations

from trajbench.paper.tables.probabilistic import partial_seed_notes
from trajbench.protocols.results import EvalResult, SceneResult


def _result(seed: int, metrics: dict, scenes=("eth", "hotel")) -> EvalResult:
    return EvalResult(
        model="m", weights=f"runs/m/{{scene}}/seed{seed}/best", protocol="eth_ucy", k=20,
        seeds=[0], scenes=[SceneResult(s, dict(metrics), 10, 20) for s in scenes],
        config={"paper_job": {"name": f"m.seed{seed}", "train_seed": seed}}, provenance={},
    )  # fmt: skip


def test_a_metric_on_fewer_seeds_than_its_row_is_named_with_its_seeds():
    main = [_result(s, {"ade": 1.0, "nll": 2.0}) for s in (0, 1, 2)]
    amd = [_result(s, {"amd": 3.0, "amv": 0.1}) for s in (1, 2)]
    notes = partial_seed_notes({"Row A": main + amd})
    assert notes == [
        "Row A: AMD, AMV from training seeds 1, 2 only (of 0, 1, 2); the other seeds' jobs "
        "have not run yet."
    ]


def test_complete_or_absent_metrics_give_no_note():
    main = [_result(s, {"ade": 1.0}) for s in (0, 1)]
    every = main + [_result(s, {"amd": 3.0, "amv": 0.1}) for s in (0, 1)]
    assert partial_seed_notes({"Row": every, "Other": main}) == []
    # a scene with fewer seeds of its own (a diverged run) is not a partial metric
    uneven = [_result(0, {"ade": 1.0, "amd": 2.0}), _result(1, {"ade": 1.0}, scenes=("eth",))]
    uneven.append(_result(1, {"amd": 2.0}, scenes=("eth",)))
    assert partial_seed_notes({"Row": uneven}) == []
