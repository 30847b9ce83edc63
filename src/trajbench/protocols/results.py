"""The one results schema every evaluation writes and every report reads."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_json

SCHEMA_VERSION = 1


@dataclass
class SceneResult:
    """Metrics of one model on one scene (or robot scenario).

    ``metrics`` maps a registered metric name to its value (None where the metric is
    not defined for the model, e.g. analytic NLL of a sample-only predictor).
    ``metrics_std`` holds the std over sampling seeds when several were run.
    """

    scene: str
    metrics: dict[str, float | None]
    num_windows: int
    num_agents: int
    metrics_std: dict[str, float | None] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class EvalResult:
    model: str
    weights: str
    protocol: str
    k: int
    seeds: list[int]
    scenes: list[SceneResult]
    config: dict[str, Any]
    provenance: dict[str, Any]
    schema_version: int = SCHEMA_VERSION

    def scene(self, name: str) -> SceneResult:
        for s in self.scenes:
            if s.scene == name:
                return s
        raise KeyError(f"no scene {name!r} in results of {self.model}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> EvalResult:
        """The result in ``d``; anything else (a list, a string, missing or unknown
        fields) is a ValueError saying what was expected."""
        if not isinstance(d, dict):
            raise ValueError(f"a JSON {type(d).__name__}, expected a result object")
        if d.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"results schema {d.get('schema_version')} is not {SCHEMA_VERSION}; regenerate"
            )
        try:
            if not isinstance(d["scenes"], list):
                raise TypeError("scenes is not a list")
            scenes = [SceneResult(**s) for s in d["scenes"]]
            return EvalResult(**{**d, "scenes": scenes})
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a results document ({type(e).__name__}: {e})") from None

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict())

    @staticmethod
    def load(path: str | Path) -> EvalResult:
        """Read a result file; a malformed one is a ValueError naming it."""
        try:
            with open(path, encoding="utf-8") as f:
                return EvalResult.from_dict(json.load(f))
        except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
            raise ValueError(f"{path}: unreadable result: {e}") from None
