"""One registry for every predictor: in-package decorators plus an entry-point group.

Third-party packages expose ``[project.entry-points."trajbench.models"]`` with
``name = "pkg.module:factory"``; factories are loaded lazily, on first use.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points

from trajbench.models.base import Predictor

ENTRY_POINT_GROUP = "trajbench.models"
_BUILTIN_MODULES = (
    "trajbench.models.social_stgcnn",
    "trajbench.models.constant_velocity",
    "trajbench.models.cvae_stgcnn",
    "trajbench.models.spp_cvae",
    "trajbench.models.cvae_variants",
)

Factory = Callable[..., Predictor]
_REGISTRY: dict[str, Factory] = {}
_loaded = False


class UnknownModelError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def register_model(name: str) -> Callable[[Factory], Factory]:
    """Register ``factory(**overrides) -> Predictor`` under ``name``."""

    def deco(factory: Factory) -> Factory:
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"model {name!r} is registered twice")
        _REGISTRY[name] = factory
        return factory

    return deco


def _load_all() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for mod in _BUILTIN_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in _REGISTRY:
            _REGISTRY[ep.name] = _lazy(ep)


def _lazy(ep) -> Factory:
    def factory(**overrides):
        return ep.load()(**overrides)

    factory.__name__ = f"entry_point:{ep.value}"
    return factory


def reset_registry_cache() -> None:
    """Forget entry points so newly installed plugins are seen (for tests and notebooks)."""
    global _loaded
    for name in [n for n, f in _REGISTRY.items() if f.__name__.startswith("entry_point:")]:
        del _REGISTRY[name]
    _loaded = False


def list_models() -> list[str]:
    _load_all()
    return sorted(_REGISTRY)


def create_model(name: str, weights: str | None = None, **overrides) -> Predictor:
    """Build a registered predictor; ``weights`` is a path or a name the model resolves."""
    _load_all()
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, _REGISTRY, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise UnknownModelError(
            f"unknown model {name!r}.{hint} Registered: {', '.join(sorted(_REGISTRY))}"
        )
    if weights is not None:
        overrides["weights"] = weights
    _check_options(name, _REGISTRY[name], overrides)
    return _REGISTRY[name](**overrides)


def _check_options(name: str, factory: Callable, overrides: dict) -> None:
    """A misspelt option is named, with the ones the model takes, instead of a TypeError."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    unknown = sorted(set(overrides) - set(params))
    if unknown:
        known = ", ".join(sorted(set(params) - {"weights"})) or "none"
        raise ValueError(f"model {name!r} takes no option {', '.join(unknown)}; it takes: {known}")
