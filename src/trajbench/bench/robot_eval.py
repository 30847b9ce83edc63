"""The robot protocol: ETH/UCY-pretrained models on PAMELA, without fine-tuning.

Each of a model's five leave-one-out checkpoints (one per ETH/UCY test scene) is
evaluated on every robot-set window; a row reports the mean ± std over those
checkpoints. Rows: all robot scenarios together (S2-S4), each scenario, and S1 (no
robot) as a control. A model without weights is evaluated once.
"""

from __future__ import annotations

from pathlib import Path

from trajbench.bench.provenance import provenance
from trajbench.bench.run_eval import EvalSpec, build_model
from trajbench.datasets.pamela import SCENARIOS, load_pamela, pamela_files
from trajbench.datasets.scenes import SCENES, data_checksums
from trajbench.protocols.evaluate import NonFinitePredictionError, evaluate_windows
from trajbench.protocols.results import EvalResult, SceneResult
from trajbench.protocols.stats import mean_and_std

ROBOT_SCENARIOS = ("S2", "S3", "S4")
ALL_ROBOT = "S2-S4"


def robot_rows(pamela) -> dict[str, list]:
    rows = {ALL_ROBOT: [w for s in ROBOT_SCENARIOS for w in pamela.scenario_windows(s)]}
    for s in (*ROBOT_SCENARIOS, "S1"):
        rows[s] = pamela.scenario_windows(s)
    return rows


def checkpoint_scenes(spec: EvalSpec, data_root: Path) -> list[str | None]:
    """The leave-one-out scenes whose checkpoints get evaluated, one per distinct file
    (None: no weights). A single checkpoint given for every scene is evaluated once."""
    seen: dict[str | None, str] = {}
    for scene in SCENES:
        _, path = build_model(spec, scene, data_root)
        seen.setdefault(path, scene)
    return [None] if None in seen else list(seen.values())


def run_robot(
    spec: EvalSpec,
    data_root: Path,
    *,
    include_robot: bool = True,
    progress=None,
) -> EvalResult:
    pamela_root = data_root / "pamela"
    pamela = load_pamela(pamela_root, scenarios=SCENARIOS, include_robot=include_robot)
    rows = robot_rows(pamela)
    ckpts = checkpoint_scenes(spec, data_root)
    per_ckpt: dict[str, dict[str, dict]] = {r: {} for r in rows}
    weights_used = {}
    for ck in ckpts:
        model, path = build_model(spec, ck or SCENES[0], data_root)
        weights_used[ck or "-"] = path
        for row, windows in rows.items():
            try:
                runs = [
                    evaluate_windows(
                        model,
                        windows,
                        metrics=spec.metrics,
                        k=spec.k,
                        seed=s,
                        batch_size=spec.batch_size,
                        sampler=spec.sampler,
                        on_batch=progress,
                        device=spec.device,
                    ).values
                    for s in spec.seeds
                ]
            except NonFinitePredictionError as e:
                raise NonFinitePredictionError(f"{row}, checkpoint {path}: {e}") from e
            per_ckpt[row][ck or "-"] = {
                m: mean_and_std([r[m] for r in runs])[0] for m in spec.metrics
            }
    scenes = []
    for row, windows in rows.items():
        metrics, stds = {}, {}
        for m in spec.metrics:
            metrics[m], stds[m] = mean_and_std([v[m] for v in per_ckpt[row].values()])
        counts = (
            pamela.scenario_counts(row).__dict__ if row != ALL_ROBOT else {"windows": len(windows)}
        )
        scenes.append(
            SceneResult(
                scene=row,
                metrics=metrics,
                num_windows=len(windows),
                num_agents=sum(int(w.scored.sum()) for w in windows),
                metrics_std=stds if len(ckpts) > 1 else {},
                extra={
                    "per_checkpoint": per_ckpt[row],
                    "robot_windows": sum(int((~w.scored).any()) for w in windows),
                    "counts": counts,
                },
            )
        )
    files = pamela_files(pamela_root)  # exactly what load_pamela read
    config = {**spec.config(), "include_robot": include_robot, "checkpoints": weights_used}
    return EvalResult(
        model=spec.model,
        weights=str(spec.weights),
        protocol="robot" if include_robot else "robot_no_node",
        k=spec.k,
        seeds=list(spec.seeds),
        scenes=scenes,
        config=config,
        provenance=provenance(
            config=config,
            data_sha256=data_checksums(files, root=data_root),
            seeds=list(spec.seeds),
            device=spec.device,
        ),
    )
