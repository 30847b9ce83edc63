"""``trajbench list``: registered models (with parameter counts), scenes and metrics."""

from __future__ import annotations


def dataset_rows() -> list[list[str]]:
    """One row per dataset of the data roots known here (``datasets.registry``)."""
    from trajbench.datasets import registry

    rows = []
    for d in registry.known_datasets(None):
        desc = d.description
        step = f"{desc.interval_s:g} s"
        rows.append([d.name, ", ".join(d.scenes), desc.layout, step, desc.units, desc.source])
    return rows


def register(sub) -> None:
    p = sub.add_parser("list", help="show registered models, scenes and metrics")
    p.set_defaults(func=run)


def run(args) -> int:
    from tabulate import tabulate

    from trajbench.datasets.scenes import SCENES
    from trajbench.models.registry import (
        broken_plugins,
        create_model,
        list_models,
        model_source,
        parameter_count,
    )
    from trajbench.protocols.metric_registry import get_metric, list_metrics

    rows = []
    for name in list_models():
        src = model_source(name)
        origin = f"{src.get('distribution') or '?'} {src.get('version') or ''}".strip()
        try:
            model = create_model(name)
        except Exception as e:  # one plugin's bug must not hide the other models
            rows.append([name, "-", origin, f"cannot be built: {type(e).__name__}: {e}"])
            continue
        about = getattr(model.meta, "description", "")
        rows.append([name, f"{parameter_count(model):,}", origin, about])
    for name, why in broken_plugins().items():
        rows.append([name, "-", "-", f"not loaded: {why}"])
    headers = ["model", "params", "from", "description"]
    print(tabulate(rows, headers=headers, tablefmt="github"))
    print(f"\nscenes: {', '.join(SCENES)} (the paper's ETH/UCY scenes; 'all' in --scenes)")
    print()
    print(tabulate(dataset_rows(), headers=["dataset", "scenes", "layout", "step", "units",
                                            "description from"], tablefmt="github"))  # fmt: skip
    mrows = [[n, get_metric(n).group, get_metric(n).description] for n in list_metrics()]
    print()
    print(tabulate(mrows, headers=["metric", "group", "description"], tablefmt="github"))
    return 0
