"""CI regression gates: metrics of committed checkpoints, and machine-independent timing.

The metric gate re-evaluates committed checkpoints on a fixed, seeded subset and compares
with stored expected values. With a fixed seed the evaluation is deterministic up to
floating-point summation order, so the tolerance only has to absorb that and BLAS
differences between machines; a broken checkpoint or a changed protocol moves ADE/FDE
by far more.

The timing gate checks ratios measured in one run on one machine (CVAE latency over
Social-STGCNN latency; batched throughput over a per-window loop), never absolute times.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from trajbench.atomic import atomic_write_json
from trajbench.bench.weights import resolve_weights
from trajbench.datasets.batch import collate
from trajbench.datasets.scenes import load_split
from trajbench.models.registry import create_model
from trajbench.protocols.evaluate import evaluate_windows

GATE_METRICS = ("ade", "fde")


@dataclass
class MetricCase:
    model: str
    weights: str
    scene: str
    k: int = 20
    seed: int = 0
    expected: dict[str, float] = field(default_factory=dict)


@dataclass
class GateResult:
    name: str
    passed: bool
    measured: float
    bound: str
    detail: str = ""


def evaluate_case(case: MetricCase, data_root: Path, model=None) -> dict[str, float]:
    if model is None:
        path = resolve_weights(case.weights, case.scene, data_root)
        model = create_model(case.model, weights=path)
    windows = load_split(data_root, case.scene, "test")
    ev = evaluate_windows(model, windows, metrics=GATE_METRICS, k=case.k, seed=case.seed)
    return {m: float(ev.values[m]) for m in GATE_METRICS}


def load_cases(path: Path) -> tuple[list[MetricCase], float]:
    """The metric cases and tolerance; a malformed file is a ValueError naming it."""
    try:
        with open(path) as f:
            spec = json.load(f)
        cases = [MetricCase(**c) for c in spec["cases"]]
        tolerance = spec["tolerance"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise ValueError(
            f"{path}: not a metric gate file ({type(e).__name__}: {e}); expected "
            '{"tolerance": <number>, "cases": [{"model", "weights", "scene", "expected"}]}'
        ) from None
    _check_number(path, "tolerance", tolerance)
    for c in cases:
        if not isinstance(c.expected, dict):
            raise ValueError(f"{path}: {c.model}:{c.scene} expected is not an object")
        for m, v in c.expected.items():
            _check_number(path, f"{c.model}:{c.scene} expected {m}", v)
    return cases, float(tolerance)


def _check_number(path: Path, what: str, value) -> None:
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{path}: {what} is {value!r}; expected a finite number")


def save_cases(path: Path, cases: list[MetricCase], tolerance: float) -> None:
    atomic_write_json(path, {"tolerance": tolerance, "cases": [asdict(c) for c in cases]})


def metric_gate(
    cases: list[MetricCase], tolerance: float, data_root: Path, models: dict | None = None
) -> list[GateResult]:
    """One result per case and metric; ``models`` may supply already-built models."""
    out = []
    for case in cases:
        key = f"{case.model}:{case.scene}"
        got = evaluate_case(case, data_root, (models or {}).get(key))
        for m in GATE_METRICS:
            exp = case.expected[m]
            diff = abs(got[m] - exp)
            out.append(
                GateResult(
                    name=f"{key} {m}",
                    passed=diff <= tolerance,
                    measured=got[m],
                    bound=f"{exp:.4f} ± {tolerance}",
                    detail=f"diff {diff:.2e}",
                )
            )
    return out


def _latencies(models: dict, batch, repeats: int) -> dict[str, float]:
    """Per model, the fastest of ``repeats`` predict calls, the models taking turns.

    Taking turns exposes every model to the same background load, and the minimum is
    the call's own cost: load from other processes only ever adds time to a call.
    """
    gens = {name: torch.Generator().manual_seed(0) for name in models}
    best = dict.fromkeys(models, float("inf"))
    with torch.inference_mode():
        for name, model in models.items():
            for _ in range(3):
                model.predict(batch, num_samples=20, generator=gens[name])
        for _ in range(repeats):
            for name, model in models.items():
                t = time.perf_counter()
                model.predict(batch, num_samples=20, generator=gens[name])
                best[name] = min(best[name], time.perf_counter() - t)
    return best


def timing_ratios(data_root: Path, repeats: int = 60) -> dict[str, float]:
    """CVAE/Social-STGCNN latency (one window) and batched/per-window throughput.

    Measured on one torch thread: tiny kernels on several threads mostly measure
    OpenMP spin-waits when anything else runs on the machine, and the ratios then
    say nothing about the code.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _timing_ratios(data_root, repeats)
    finally:
        torch.set_num_threads(threads)


def _timing_ratios(data_root: Path, repeats: int) -> dict[str, float]:
    windows = load_split(data_root, "zara1", "test")
    one = collate(windows[:1], graph_frames=8)
    stgcnn = create_model("social_stgcnn")
    cvae = create_model("cvae_stgcnn.z20")
    lat = _latencies({"cvae": cvae, "stgcnn": stgcnn}, one, repeats)
    ratio = lat["cvae"] / lat["stgcnn"]
    subset = windows[:200]
    loop = batched = float("inf")
    for _ in range(3):  # taking turns, fastest of each (see ``_latencies``)
        t = time.perf_counter()
        evaluate_windows(stgcnn, subset, metrics=GATE_METRICS, batch_size=1)
        loop = min(loop, time.perf_counter() - t)
        t = time.perf_counter()
        evaluate_windows(stgcnn, subset, metrics=GATE_METRICS, batch_size=256)
        batched = min(batched, time.perf_counter() - t)
    return {"cvae_over_stgcnn_latency": ratio, "batched_speedup": loop / batched}


def timing_gate(ratios: dict[str, float], bounds: dict[str, dict[str, float]]) -> list[GateResult]:
    out = []
    for name, b in bounds.items():
        v = ratios[name]
        ok = b.get("min", float("-inf")) <= v <= b.get("max", float("inf"))
        rng = f"[{b.get('min', '-inf')}, {b.get('max', 'inf')}]"
        out.append(GateResult(name=name, passed=ok, measured=v, bound=rng))
    return out
