"""``trajbench campaign status``: where each run and refit stands, the training left,
the time the grid has taken so far, and what ``trajbench paper --recompute`` has left to
evaluate for the same spec (docs/training.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from trajbench.train.campaign import Run
    from trajbench.train.campaign_refit import Refit

ENDED = ("done", "diverged")  # a diverged run is not resumed, nor refitted
# runs whose logged epochs count as the grid's time so far; a stale run's epochs do not
# (it trains again from scratch)
TRAINED = ("done", "diverged", "partial", "running")
SETTLED = ("current", "refused")  # evaluation states with nothing left to run


@dataclass(frozen=True)
class Evaluation:
    """The evaluation jobs of a spec by kind of state (``paper.job_states``); ``why``
    instead where they could not be counted."""

    spec: Path | None = None
    counts: dict[str, int] = field(default_factory=dict)
    why: str | None = None

    @property
    def left(self) -> int:
        # a refused job (its recorded failure has its settings now) is settled, not left
        return sum(n for k, n in self.counts.items() if k not in SETTLED)


def evaluation_counts(spec: str | None, reports: Path, data_root: str | None) -> Evaluation:
    """The state counts of the jobs ``trajbench paper --recompute --spec`` would plan
    (default ``<reports>/paper.toml``) for ``reports``; no model is loaded."""
    from trajbench.datasets.registry import resolve_data_root
    from trajbench.paper.job_states import state_counts
    from trajbench.paper.plan import plan_jobs
    from trajbench.paper.spec import SpecError, load_spec
    from trajbench.paper.spec_jobs import SPEC_FILE, checked

    path = Path(spec) if spec else Path(reports) / SPEC_FILE
    if not path.is_file():
        return Evaluation(why=f"not planned: no spec {path} (give --spec FILE)")
    root = resolve_data_root(data_root, must_exist=False)
    if not root.is_dir():
        return Evaluation(path, why=f"not checked: the data root {root} is not a folder")
    try:
        plan = plan_jobs(reports, root, spec=checked(load_spec(path, check_models=True)))
    except SpecError as e:
        raise SystemExit(f"trajbench campaign: {e}") from None
    return Evaluation(path, state_counts(plan, reports, root))


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    if seconds == 0:
        return ""
    minutes = seconds / 60
    return f"{minutes:.0f} min" if minutes < 90 else f"{minutes / 60:.1f} h"


def recorded_time(
    runs: list[tuple[Run, str]], refits: list[tuple[Refit, str]], reports: Path
) -> str:
    """The line of the time the runs (done, diverged, partial, running) and the done
    refits have taken: wall, the sums of the seconds their ``history.jsonl`` records per
    epoch (``time_s``; a stacked run's share of its process's epoch); CPU, the sum of
    ``cpu_s`` over the epochs that record it (issue 22; older epochs recorded wall only and
    are left out of it, not estimated) and of the done refits' ``refit.json`` ``cpu_s``."""
    from trajbench.train.campaign import epoch_times
    from trajbench.train.campaign_refit import refit_cpu_seconds, refit_seconds

    train, counted, stale = 0.0, 0, 0
    cpu = _CpuSum()
    for run, state in runs:
        times = epoch_times(run, reports)
        if state in TRAINED and times:
            train, counted = train + sum(wall for wall, _ in times), counted + 1
            cpu.add([c for _, c in times])
        elif state == "stale" and times:
            stale += 1
    fit, fitted, fit_cpu, fit_cpu_n = 0.0, 0, 0.0, 0
    for refit, state in refits:
        took = refit_seconds(refit.dir(reports)) if state == "done" else None
        if took is not None:
            fit, fitted = fit + took, fitted + 1
            c = refit_cpu_seconds(refit.dir(reports))
            if c is not None:
                fit_cpu, fit_cpu_n = fit_cpu + c, fit_cpu_n + 1
    line = (
        f"time recorded: {_duration(train) or '0 min'} of training (wall: the sum of the "
        f"epoch times, time_s, in the history.jsonl of {counted} run(s))"
    )
    if refits:
        line += (
            f", {_duration(fit) or '0 min'} of refits (wall: the same sum over {fitted} done "
            "refit(s))"
        )
    line += "; CPU: " + cpu.text()
    if refits:
        if fit_cpu_n:
            line += (
                f", {_duration(fit_cpu) or '0 min'} of refits (cpu_s in the refit.json of "
                f"{fit_cpu_n} of {fitted} done refit(s)"
                + ("; the others recorded wall only)" if fit_cpu_n < fitted else ")")
            )
        else:
            line += f", none recorded by the {fitted} done refit(s) (wall only)"
    if stale:
        line += f"; {stale} stale run(s) not counted (they train again)"
    return line


class _CpuSum:
    """The CPU seconds of the epochs that record ``cpu_s``, and a count of those that
    do not (older epochs: wall only)."""

    def __init__(self) -> None:
        self.seconds, self.epochs, self.runs = 0.0, 0, 0
        self.wall_epochs, self.wall_runs = 0, 0

    def add(self, cpu: list[float | None]) -> None:
        known = [c for c in cpu if c is not None]
        self.seconds += sum(known)
        self.epochs += len(known)
        self.runs += bool(known)
        self.wall_epochs += len(cpu) - len(known)
        self.wall_runs += len(known) < len(cpu)

    def text(self) -> str:
        if not self.epochs:
            return (
                f"none recorded for training (its {self.wall_epochs:,} epoch(s) predate cpu_s "
                "and recorded wall only)"
            )
        text = (
            f"{_duration(self.seconds) or '0 min'} of training (the sum of cpu_s over the "
            f"{self.epochs:,} epoch(s) of {self.runs} run(s) that record it"
        )
        if self.wall_epochs:
            text += (
                f"; {self.wall_epochs:,} older epoch(s) of {self.wall_runs} run(s) recorded "
                "wall only and are not in it"
            )
        return text + ")"


def evaluation_line(evaluation: Evaluation, training_ended: bool) -> str:
    where = f" of {evaluation.spec}" if evaluation.spec else ""
    if evaluation.why:
        return f"evaluation{where}: {evaluation.why}"
    counts = ", ".join(f"{n} {k}" for k, n in evaluation.counts.items()) or "no job planned"
    line = f"evaluation{where}: {counts}"
    if evaluation.counts.get("refused"):
        line += " (refused: reports/results/failed/ records why; --retry-failed runs them)"
    if evaluation.left:
        line += " (trajbench paper --recompute)"
    if not training_ended:
        line += "; the runs left to train add or change jobs when they finish"
    return line


def print_status(
    runs: list[Run],
    reports: Path,
    jobs: int,
    planned: int | None = None,
    refits: list[Refit] = (),
    evaluation: Evaluation | None = None,
) -> None:
    """The run table (then the refits), the counts by state, an estimate of the
    training and refitting left, the time recorded so far and, given ``evaluation``, the
    evaluation jobs left; with a Ray campaign's state file, also queued and failed runs
    and where each one runs."""
    from tabulate import tabulate

    from trajbench.train.campaign import epochs, status, time_left
    from trajbench.train.campaign_refit import refit_status, refit_time_left
    from trajbench.train.campaign_state import is_live, load_state, shown

    left = time_left(runs, reports, planned)
    fit_left = refit_time_left(list(refits), reports)
    doc = load_state(reports)
    rows, counts, fit_counts = [], {}, {}
    run_states, fit_states = [], []
    for r in runs:
        on_disk = status(r, reports)
        run_states.append((r, on_disk))
        state, where = shown(doc, r, on_disk)
        done = epochs(r, reports)
        counts[state] = counts.get(state, 0) + 1
        progress = f"{done[0]}/{done[1]}" if done else ""
        rows.append([r.folder or r.model, r.scene, r.seed, state, progress, _duration(left[r])])
        if doc:
            rows[-1].append(where)
    for f in refits:
        state = refit_status(f, reports)
        fit_states.append((f, state))
        fit_counts[state] = fit_counts.get(state, 0) + 1
        rows.append([f.folder, f.scene, f.seed, state, "refit", _duration(fit_left[f])])
        if doc:
            rows[-1].append("")
    headers = ["model", "scene", "seed", "status", "epochs", "left"] + (["where"] if doc else [])
    print(tabulate(rows, headers=headers, tablefmt="github"))
    if doc:
        going = "going" if is_live(doc) else "ended"
        print(f"{doc.get('executor')} campaign {going} (state of {doc.get('updated')}, "
              f"driver on {doc.get('driver', {}).get('host')})")  # fmt: skip
    if runs:
        print(", ".join(f"{n} {state}" for state, n in sorted(counts.items())))
    if refits:
        print("refits: " + ", ".join(f"{n} {state}" for state, n in sorted(fit_counts.items())))
    times = list(left.values()) + list(fit_left.values())
    known = [v for v in times if v]
    unknown = sum(v is None for v in times)
    if known or unknown:
        total = sum(known)
        line = (
            f"training left: about {_duration(total) or '0 min'} of one core, "
            f"{_duration(total / max(jobs, 1)) or '0 min'} at --jobs {jobs} "
            "(from the epoch times in each history.jsonl"
            + (", refits included)" if any(fit_left.values()) else ")")
        )
        if unknown:
            line += f"; {unknown} run(s) have no epoch times to estimate from"
        print(line)
    if runs or refits:
        print(recorded_time(run_states, fit_states, reports))
    ended = all(s in ENDED for s in counts) and all(s in ENDED for s in fit_counts)
    if evaluation is not None:
        print(evaluation_line(evaluation, ended))
    if ended and evaluation is not None and not evaluation.why and not evaluation.left:
        print("nothing left to train or evaluate")
    elif ended:
        print("nothing left to train or refit")
