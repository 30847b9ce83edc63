"""The training campaign: the paper's grid of runs, a few at a time, resumable.

Every run lives in ``<reports>/runs/<model>/<scene>/seed<k>/`` and is a plain
``trajbench train`` subprocess (one torch thread each, so ``jobs`` runs share the cores
without oversubscribing them). A finished run is skipped; an interrupted one resumes
from its ``last/`` state. Runs are ordered seed-major so that a stopped campaign
still has one seed of every cell.
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from trajbench.bench.device import resolve_device
from trajbench.datasets import PIPELINE_VERSION
from trajbench.datasets.scenes import SCENES
from trajbench.train.runlock import is_locked

FULL = ("social_stgcnn", "cvae_stgcnn.z20", "spp_cvae")
ETH_ONLY = ("cvae_stgcnn.z10", "cvae_stgcnn.z30")


@dataclass(frozen=True)
class Run:
    model: str
    scene: str
    seed: int
    # a benchmark spec's own row (paper.spec_jobs): its runs/ folder (default: the model)
    # and the ``--set KEY=VALUE`` flags of its training config
    folder: str | None = None
    sets: tuple[str, ...] = ()

    def dir(self, reports: Path) -> Path:
        return reports / "runs" / (self.folder or self.model) / self.scene / f"seed{self.seed}"


def paper_grid(seeds: int = 3) -> list[Run]:
    """Every run of the grid, most needed first: seed by seed, the ETH comparison
    (Social-STGCNN, CVAE z20, SPP), then Table I's other scenes, then the latent-length
    study, then the SPP ablation on the remaining scenes."""
    others = [s for s in SCENES if s != "eth"]
    runs = []
    for seed in range(seeds):
        runs += [Run(m, "eth", seed) for m in FULL]
        runs += [Run(m, s, seed) for s in others for m in FULL[:2]]
        runs += [Run(m, "eth", seed) for m in ETH_ONLY]
        runs += [Run(FULL[2], s, seed) for s in others]
    return runs


TO_TRAIN = ("new", "partial", "stale")


def retire(run: Run, reports: Path) -> Path:
    """Move a stale run's folder to ``<reports>/runs/.retired/`` (git keeps the committed
    copy; the folder is ignored) so that the run trains again from its first epoch."""
    src = run.dir(reports)
    dst = reports / "runs" / ".retired" / src.relative_to(reports / "runs")
    dst = dst.with_name(f"{dst.name}.pipeline{trained_pipeline(run, reports)}")
    if dst.exists():
        shutil.rmtree(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    src.rename(dst)
    return dst


def running(run: Run, reports: Path) -> bool:
    """Whether a live process holds this run's directory (``runlock``): the kernel drops
    the lock when the process ends, so a finished run is never "running" (a pid file's
    pid may have been reused). The one "is this run taken" check of both executors (the
    Ray executor calls it on the worker before it starts a run)."""
    return is_locked(run.dir(reports))


def trained_pipeline(run: Run, reports: Path) -> int | None:
    """The data pipeline (``trajbench.datasets.PIPELINE_VERSION``) the run's epochs were
    trained on, from its ``last/`` (else ``best/``) meta: 1 where the provenance predates
    the field, None where the run has no meta or no provenance to tell."""
    for kind in ("last", "best"):
        try:
            with open(run.dir(reports) / kind / "meta.json") as f:
                prov = json.load(f).get("provenance")
        except (OSError, ValueError, AttributeError):
            continue
        if not isinstance(prov, dict):
            return None
        try:
            return int(prov.get("data_pipeline", 1))
        except (TypeError, ValueError):
            return None
    return None


def status(run: Run, reports: Path) -> str:
    """'done', 'running', 'partial' (resumable), 'diverged' (stopped on a non-finite
    loss, not resumed), 'stale' (trained, diverged or begun on an older data pipeline:
    ``campaign run`` retires it and trains it again from scratch) or 'new'."""
    if running(run, reports):
        return "running"
    made_on = trained_pipeline(run, reports)
    if made_on is not None and made_on < PIPELINE_VERSION:
        return "stale"
    if (run.dir(reports) / "diverged.json").is_file():
        return "diverged"
    meta = run.dir(reports) / "last" / "meta.json"
    if not meta.is_file():
        return "done" if (run.dir(reports) / "best" / "weights.pt").is_file() else "new"
    with open(meta) as f:
        m = json.load(f)
    return "done" if m["epochs_done"] >= m["config"]["epochs"] else "partial"


def finished(run: Run, reports: Path) -> bool:
    """Whether the run trained all its epochs and is not running: 'done', or 'stale' but
    complete (not diverged). The tables keep a stale run's rows, labelled with the data
    pipeline it was trained on, until ``campaign run`` has trained it again."""
    state = status(run, reports)
    if state != "stale":
        return state == "done"
    if (run.dir(reports) / "diverged.json").is_file():
        return False
    done = epochs(run, reports)
    return done is not None and done[0] >= done[1]


def epochs(run: Run, reports: Path) -> tuple[int, int] | None:
    """(epochs done, epochs planned) from the run's ``last/`` state, if it has one."""
    meta = run.dir(reports) / "last" / "meta.json"
    try:
        with open(meta) as f:
            m = json.load(f)
        return int(m["epochs_done"]), int(m["config"]["epochs"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def epoch_seconds(run: Run, reports: Path) -> list[float]:
    """Wall seconds of each epoch the run has logged (``history.jsonl``), in order."""
    out = []
    try:
        with open(run.dir(reports) / "history.jsonl") as f:
            for line in f:
                try:
                    out.append(float(json.loads(line)["time_s"]))
                except (ValueError, KeyError, TypeError):
                    continue  # a line cut by a kill; the trainer rewrites it on resume
    except OSError:
        pass
    return out


def time_left(runs: list[Run], reports: Path, planned: int = 250) -> dict[Run, float | None]:
    """Estimated seconds of training left per run; None where nothing to estimate from.

    A run that has epochs uses the median of its own last 20. A new run uses the median
    epoch of the finished runs of the same model and scene (any seed), else of the same
    model. The times are those of the machine and load the runs had, so this is a guide,
    not a measurement."""
    logged = {r: epoch_seconds(r, reports) for r in runs}
    pooled: dict[tuple[str, ...], list[float]] = {}
    for r, times in logged.items():
        for key in ((r.model, r.scene), (r.model,)):
            pooled.setdefault(key, []).extend(times)
    out: dict[Run, float | None] = {}
    for r in runs:
        state = status(r, reports)
        if state in ("done", "diverged"):
            out[r] = 0.0
            continue
        fresh = state in ("new", "stale")
        done, total = (0, planned) if fresh else (epochs(r, reports) or (0, planned))
        own = [] if fresh else logged[r][-20:]
        times = own or pooled.get((r.model, r.scene)) or pooled.get((r.model,))
        out[r] = (total - done) * statistics.median(times) if times else None
    return out


def command(
    run: Run, reports: Path, data_root: str | None, resume: bool, extra: tuple[str, ...] = ()
) -> list[str]:
    """The ``trajbench train`` command line of one run; ``extra`` adds flags (``--epochs``)."""
    cmd = [
        sys.executable,
        "-m",
        "trajbench.cli.cli",
        "train",
        "--model",
        run.model,
        "--scene",
        run.scene,
        "--seed",
        str(run.seed),
        "--out",
        str(run.dir(reports)),
        "--threads",
        "1",
        "--no-progress",
    ]
    if data_root:
        cmd += ["--data-root", data_root]
    cmd += [f for s in run.sets for f in ("--set", s)]
    return cmd + list(extra) + (["--resume"] if resume else [])


def train_flags(epochs: int | None = None, device: str | None = None) -> tuple[str, ...]:
    """Flags every run of a campaign passes to ``trajbench train`` besides its cell's."""
    flags = ("--epochs", str(epochs)) if epochs is not None else ()
    return flags + (("--device", device) if device else ())


def retryable(run: Run, reports: Path, rc: int) -> bool:
    """A failed run is tried again, unless it diverged (exit 3 or ``diverged.json``): the
    same seed diverges again, so a retry would only burn time."""
    return rc != 3 and status(run, reports) != "diverged"


def run_campaign(
    runs: list[Run],
    reports: Path,
    *,
    jobs: int = 2,
    data_root: str | None = None,
    epochs: int | None = None,
    retries: int = 0,
    device: str | None = None,
) -> list[tuple[Run, int]]:
    """Train ``runs`` as local subprocesses, ``jobs`` at a time; a run that fails (other
    than by diverging) is started again, resuming, up to ``retries`` more times. Each run
    trains on ``device`` (cpu when None; checked before the first run starts)."""
    if device is not None:
        resolve_device(device)
    tries: dict[Run, int] = {}
    states = {r: status(r, reports) for r in runs}
    todo = [r for r in runs if states[r] in TO_TRAIN]
    elsewhere = [r for r in runs if states[r] == "running"]
    done = sum(s == "done" for s in states.values())
    print(
        f"{done} of {len(runs)} runs done, {len(elsewhere)} running elsewhere; {len(todo)} to go",
        flush=True,
    )
    active: list[tuple[Run, subprocess.Popen]] = []
    finished: list[tuple[Run, int]] = []
    while todo or active:
        elsewhere = [r for r in elsewhere if running(r, reports)]
        while todo and len(active) + len(elsewhere) < jobs:
            run = todo.pop(0)
            now = status(run, reports)
            if now == "running":  # another campaign took it since this one started
                elsewhere.append(run)
                continue
            if now not in TO_TRAIN:
                continue
            if now == "stale":
                print(f"retire {retire(run, reports)} (trained on an older data pipeline)")
            out = run.dir(reports)
            out.mkdir(parents=True, exist_ok=True)
            resume = now == "partial"
            log = open(out / "stdout.log", "a")
            cmd = command(run, reports, data_root, resume, train_flags(epochs, device))
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            tries[run] = tries.get(run, 0) + 1
            (out / "campaign.pid").write_text(str(proc.pid))
            active.append((run, proc))
            print(f"start {run.model} {run.scene} seed{run.seed}", flush=True)
        time.sleep(5)
        for run, proc in list(active):
            if proc.poll() is not None:
                active.remove((run, proc))
                rc = proc.returncode
                print(f"end {run.model} {run.scene} seed{run.seed}: rc={rc}", flush=True)
                if rc != 0 and tries[run] <= retries and retryable(run, reports, rc):
                    todo.insert(0, run)
                    print(f"retry {run.model} {run.scene} seed{run.seed}", flush=True)
                    continue
                finished.append((run, rc))
    return finished


WEIGHT_FILES = ("last/state.pt", "best/weights.pt")


def differing_weights(a: Path, b: Path) -> list[str]:
    """The weight files of run folder ``a`` whose tensors are not bitwise those of ``b``
    (``last/``'s final model and ``best/``), e.g. one executor's run against another's."""
    import torch

    out = []
    for name in WEIGHT_FILES:
        x, y = (torch.load(d / name, weights_only=True) for d in (a, b))
        x, y = (t["model"] if "model" in t else t for t in (x, y))
        if x.keys() != y.keys() or not all(torch.equal(x[k], y[k]) for k in x):
            out.append(name)
    return out
