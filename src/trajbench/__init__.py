"""trajbench: a reproducibility and benchmark harness for pedestrian trajectory predictors.

The public API (``trajbench.evaluate``, ``load_results``, ``list_models``,
``create_model``) is imported on first use, so ``import trajbench`` stays cheap.
"""

__version__ = "0.1.0"

__all__ = ["create_model", "evaluate", "list_models", "load_results"]


def __getattr__(name: str):
    if name in __all__:
        from trajbench import api

        return getattr(api, name)
    raise AttributeError(f"module 'trajbench' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
