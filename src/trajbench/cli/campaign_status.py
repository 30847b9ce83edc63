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


@dataclass(frozen=True)
class Evaluation:
    """The evaluation jobs of a spec by kind of state (``paper.job_states``); ``why``
    instead where they could not be counted."""

    spec: Path | None = None
    counts: dict[str, int] = field(default_factory=dict)
    why: str | None = None

    @property
    def left(self) -> int:
        return sum(n for k, n in self.counts.items() if k != "current")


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
    refits have taken: the sums of the wall seconds their ``history.jsonl`` records per
    epoch (``time_s``; a stacked run's share of its process's epoch)."""
    from trajbench.train.campaign import epoch_seconds
    from trajbench.train.campaign_refit import refit_seconds

    train, counted, stale = 0.0, 0, 0
    for run, state in runs:
        times = epoch_seconds(run, reports)
        if state in TRAINED and times:
            train, counted = train + sum(times), counted + 1
        elif state == "stale" and times:
            stale += 1
    fit, fitted = 0.0, 0
    for refit, state in refits:
        took = refit_seconds(refit.dir(reports)) if state == "done" else None
        if took is not None:
            fit, fitted = fit + took, fitted + 1
    line = (
        f"time recorded: {_duration(train) or '0 min'} of training (wall: the sum of the "
        f"epoch times, time_s, in the history.jsonl of {counted} run(s))"
    )
    if refits:
        line += (
            f", {_duration(fit) or '0 min'} of refits (wall: the same sum over {fitted} done "
            "refit(s); refit.json records no time)"
        )
    line += "; no CPU time is recorded"
    if stale:
        line += f"; {stale} stale run(s) not counted (they train again)"
    return line


def evaluation_line(evaluation: Evaluation, training_ended: bool) -> str:
    where = f" of {evaluation.spec}" if evaluation.spec else ""
    if evaluation.why:
        return f"evaluation{where}: {evaluation.why}"
    counts = ", ".join(f"{n} {k}" for k, n in evaluation.counts.items()) or "no job planned"
    line = f"evaluation{where}: {counts}"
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
