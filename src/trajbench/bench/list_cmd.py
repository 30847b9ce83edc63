"""``trajbench list``: registered models (with parameter counts), scenes and metrics."""

from __future__ import annotations

from tabulate import tabulate

from trajbench.datasets.scenes import SCENES
from trajbench.models.registry import create_model, list_models
from trajbench.protocols.metric_registry import get_metric, list_metrics


def parameter_count(model) -> int:
    params = getattr(model, "parameters", None)
    return sum(p.numel() for p in params()) if params else 0


def register(sub) -> None:
    p = sub.add_parser("list", help="show registered models, scenes and metrics")
    p.set_defaults(func=run)


def run(args) -> int:
    rows = []
    for name in list_models():
        model = create_model(name)
        rows.append([name, f"{parameter_count(model):,}", model.meta.description])
    print(tabulate(rows, headers=["model", "params", "description"], tablefmt="github"))
    print(f"\nscenes: {', '.join(SCENES)}")
    mrows = [[n, get_metric(n).group, get_metric(n).description] for n in list_metrics()]
    print()
    print(tabulate(mrows, headers=["metric", "group", "description"], tablefmt="github"))
    return 0
