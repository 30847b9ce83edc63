"""The campaign on Ray (``trajbench campaign run --executor ray``): one Ray task per run.

Each task runs the run's plain ``trajbench train`` command on a worker, as the local
executor does, so what ``trajbench train`` guarantees (resume from ``last/``, the run
lock, the divergence stop) holds on any worker. The driver (this process) submits the
runs, retries a failed one up to ``retries`` times (never a diverged one: the same seed
diverges again), and keeps ``<reports>/runs/campaign_state.json`` for ``campaign status``.

Where results go:

* shared: the workers see the driver's reports folder at the same path (a shared
  filesystem; ``results="auto"`` finds out per task), and train in it directly.
* ship: otherwise each task gets the run folder's files from the driver (a partial run
  resumes from them), trains in a scratch folder on its worker, and streams the files
  back after every epoch; the driver writes them atomically, ``last/state.pt`` last,
  so a worker that dies loses at most the epoch it was in.

Ray retries nothing itself (``max_retries=0``): a retry must resume from the files as
they are now, not re-send the first attempt's.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from trajbench.atomic import atomic_write_bytes
from trajbench.bench.provenance import WORKER_ENV
from trajbench.train.campaign import (
    Run,
    command,
    epochs,
    retire,
    retryable,
    running,
    status,
    train_flags,
)
from trajbench.train.campaign_state import HEARTBEAT_S, CampaignState, load_state
from trajbench.train.runlock import LOCK_FILE, RunLocked, run_lock
from trajbench.train.train import STATE_FILE

EXTRA_HINT = "pip install -e '.[ray]'"
RESULTS = ("auto", "shared", "ship")
COMMIT = f"last/{STATE_FILE}"  # the trainer writes it last in every epoch: the commit point
# a run folder's lock is the holder's own (and an atomic write over it would replace the
# file another process has locked); campaign.pid: what older campaigns wrote
NOT_SHIPPED = ("campaign.pid", LOCK_FILE)
RETRY_WAIT_S = 30.0
RAY_MEMORY_MONITOR = "RAY_memory_monitor_refresh_ms"
# sets the parent-death signal, then becomes the trainer: a worker killed by Ray, the
# OOM killer or a lost node takes its run with it, instead of leaving it training unseen
_DIE_WITH_PARENT = (
    "import ctypes, os, sys; parent = int(sys.argv[1]); "
    "ctypes.CDLL(None).prctl(1, 9); "  # PR_SET_PDEATHSIG, SIGKILL
    "os.getppid() == parent or os._exit(1); "
    "os.execv(sys.argv[2], sys.argv[2:])"
)


def require_ray():
    """The ``ray`` module, or a one-line error naming the extra that installs it."""
    try:
        import ray
    except ImportError as e:
        raise SystemExit(
            f"--executor ray needs Ray, which is not installed ({e}); install the extra: "
            f"{EXTRA_HINT}"
        ) from None
    return ray


# ----------------------------------------------------------------------- the worker


def _sees_reports(reports: Path, campaign_id: str) -> bool:
    """Whether this worker sees the driver's reports folder (the driver's state file,
    with this campaign's id, at the same path)."""
    doc = load_state(reports)
    return bool(doc) and doc.get("campaign_id") == campaign_id


def _signature(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


class _Changes:
    """The files of a run folder changed since the last call, as ``{relative path: bytes}``.

    ``last/state.pt`` is read first: the trainer writes it after everything else of an
    epoch, so every file read after it is at least as new, and the driver's copy never
    pairs a newer state with older files (which a resume could not repair)."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.seen: dict[str, tuple[int, int, int] | None] = {}

    def __call__(self, *, commits_only: bool) -> dict[str, bytes]:
        commit = self.run_dir / COMMIT
        if commits_only and _signature(commit) == self.seen.get(COMMIT):
            return {}
        out: dict[str, bytes] = {}
        paths = [commit] + sorted(p for p in self.run_dir.rglob("*") if p != commit)
        for path in paths:
            rel = path.relative_to(self.run_dir).as_posix()
            if rel in NOT_SHIPPED or path.name.startswith(".") or not path.is_file():
                continue  # ".name.xxx.tmp": an atomic write in progress
            sig = _signature(path)
            if sig is None or sig == self.seen.get(rel):
                continue
            try:
                out[rel] = path.read_bytes()
            except OSError:
                continue  # replaced meanwhile; the next call ships the new one
            self.seen[rel] = sig
        return out


def _scratch() -> Path:
    """A fresh scratch folder for a shipped run, ``<tmp>/trajbench-scratch/<pid>-xxxx``;
    those of workers that died (killed tasks skip their clean-up) are removed first."""
    parent = Path(tempfile.gettempdir()) / "trajbench-scratch"
    parent.mkdir(exist_ok=True)
    for old in parent.iterdir():
        pid = old.name.split("-", 1)[0]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=parent))


def _tail(path: Path, lines: int = 5) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def train_task(
    cell: tuple[str, str, int],
    reports: str,
    campaign_id: str,
    data_root: str | None,
    flags: tuple[str, ...],
    results: str,
    shipped: dict[str, bytes] | None,
    poll_s: float,
    wait_s: float = 0.0,
) -> Iterator[dict[str, Any]]:
    """One run on a Ray worker: a generator of events for the driver ("started",
    "progress", "files", "elsewhere", and "exit" with the trainer's exit status).

    ``wait_s``: how long a run that looks taken may take to become free (a retry: the
    killed attempt's trainer may still be dying) before it counts as another's."""
    import ray

    run = Run(*cell)
    node = ray.get_runtime_context().get_node_id()
    host = socket.gethostname()
    shared = results != "ship" and _sees_reports(Path(reports), campaign_id)
    if results == "shared" and not shared:
        yield {"event": "exit", "rc": 2, "files": {},
               "tail": f"{host} does not see the driver's reports folder {reports} "
                       "(not a shared filesystem?); use --results ship or auto"}  # fmt: skip
        return
    scratch = None if shared else _scratch()
    root = Path(reports) if shared else scratch
    run_dir = run.dir(root)
    try:
        deadline = time.monotonic() + wait_s
        while shared and running(run, root):
            if time.monotonic() >= deadline:
                yield {"event": "elsewhere", "host": host, "node": node}
                return
            time.sleep(0.2)
        if not shared:
            for rel, data in (shipped or {}).items():
                atomic_write_bytes(run_dir / rel, data)
        run_dir.mkdir(parents=True, exist_ok=True)
        resume = status(run, root) == "partial"
        cmd = command(run, root, data_root, resume, flags)
        if sys.platform == "linux":
            cmd = [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), *cmd]
        env = {**os.environ, WORKER_ENV: node}
        with open(run_dir / "stdout.log", "ab") as log:
            changes = None if shared else _Changes(run_dir)
            if changes:
                changes(commits_only=False)  # what the driver sent is not sent back
            # in a shared folder the trainer's own run lock marks the run taken
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        yield {"event": "started", "host": host, "node": node, "pid": os.getpid(),
               "train_pid": proc.pid, "shared": shared, "resume": resume}  # fmt: skip
        progress = epochs(run, root)
        while proc.poll() is None:
            time.sleep(poll_s)
            now = epochs(run, root)
            files = changes(commits_only=True) if changes else {}
            if files or now != progress:
                progress = now
                yield {"event": "files" if files else "progress", "files": files, "epochs": now}
        files = changes(commits_only=False) if changes else {}
        tail = _tail(run_dir / "stdout.log")
        _remove(scratch)  # before the last event: the driver may stop Ray once it has it
        yield {"event": "exit", "rc": proc.returncode, "files": files, "tail": tail}
    finally:
        _remove(scratch)


def _remove(scratch: Path | None) -> None:
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)


# ----------------------------------------------------------------------- the driver


def _files(run_dir: Path) -> dict[str, bytes]:
    """The run folder's files to send to a worker (a partial run resumes from them)."""
    if not run_dir.is_dir():
        return {}
    return {
        p.relative_to(run_dir).as_posix(): p.read_bytes()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file() and p.name not in NOT_SHIPPED and not p.name.startswith(".")
    }


def _write_back(run_dir: Path, files: dict[str, bytes]) -> None:
    """A worker's files, each atomically, the commit point last (as the trainer does)."""
    for rel in sorted(files, key=lambda r: r == COMMIT):
        atomic_write_bytes(run_dir / rel, files[rel])


class _Claims:
    """The driver's claims on the runs it trains through a worker's scratch folder: it
    holds each one's run lock (``train.runlock``), the lock a trainer holds on a run it
    trains in place, so another campaign on this filesystem sees the run taken
    (``campaign.running``) and the kernel drops the claim if the driver dies."""

    def __init__(self) -> None:
        self._held: dict[Run, Any] = {}

    def __contains__(self, run: Run) -> bool:
        return run in self._held

    def __iter__(self) -> Iterator[Run]:
        return iter(list(self._held))

    def take(self, run: Run, reports: Path) -> bool:
        """Claim ``run``; False if another live process holds it."""
        if run in self._held:
            return True
        lock = run_lock(run.dir(reports))
        try:
            lock.__enter__()
        except RunLocked:
            return False
        self._held[run] = lock
        return True

    def release(self, run: Run) -> None:
        lock = self._held.pop(run, None)
        if lock is not None:
            lock.__exit__(None, None, None)


def _say(run: Run, what: str) -> None:
    print(f"{what} {run.model} {run.scene} seed{run.seed}", flush=True)


def run_campaign_ray(
    runs: list[Run],
    reports: Path,
    *,
    address: str | None = None,
    jobs: int = 2,
    data_root: str | None = None,
    epochs: int | None = None,
    retries: int = 2,
    device: str | None = None,
    results: str = "auto",
    poll_s: float = 2.0,
) -> list[tuple[Run, int]]:
    """Train ``runs`` as Ray tasks; the (run, exit status) of each run that ended.

    Connects to the cluster at ``address`` ("auto": the one this node belongs to), or
    with no address starts a local Ray instance of ``jobs`` CPUs (and stops it after).
    An already initialised Ray (a test, a notebook) is used as it is. Each run asks
    for one CPU, and one GPU when ``device`` is a CUDA device."""
    if results not in RESULTS:
        raise ValueError(f"results must be one of {', '.join(RESULTS)}, not {results!r}")
    ray = require_ray()
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address)
        else:
            # Ray's memory monitor kills workers when the node, other users' processes
            # included, nears full memory; a run's own memory is small and steady, so on
            # a shared machine it kills runs for others' use (set the variable to keep it)
            os.environ.setdefault(RAY_MEMORY_MONITOR, "0")
            ray.init(num_cpus=jobs, include_dashboard=False)
    try:
        with _terminate_as_interrupt():
            return _drive(ray, runs, reports.resolve(), data_root, epochs, retries, device,
                          results, poll_s, address)  # fmt: skip
    finally:
        if started_here:
            ray.shutdown()


@contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM (``kill``, Slurm's time limit) stops the driver as Ctrl-C does: its tasks
    are cancelled and the state file closed, instead of leaving runs training unseen."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _drive(ray, runs, reports, data_root, epochs, retries, device, results, poll_s, address):
    data_root = str(Path(data_root).resolve()) if data_root else None
    state = CampaignState(reports, runs, "ray", address)
    todo = []
    for run in runs:
        now = status(run, reports)
        if now == "stale":
            print(f"retire {retire(run, reports)} (trained on an older data pipeline)")
            now = "new"
        if now in ("new", "partial"):
            todo.append(run)
        else:
            state.set(run, state="elsewhere" if now == "running" else now)
    state.write()  # before any task: a worker finds out from it whether it shares reports/
    print(f"{len(runs) - len(todo)} of {len(runs)} runs done or running elsewhere; "
          f"{len(todo)} to go on Ray", flush=True)  # fmt: skip
    options: dict[str, Any] = {"num_cpus": 1, "max_retries": 0}
    if device and device.startswith("cuda"):
        options["num_gpus"] = 1
    task = ray.remote(**options)(train_task)
    flags = train_flags(epochs, device)  # the trainer's --device, where it has one
    inflight: dict[Any, Run] = {}
    claimed = _Claims()
    finished: list[tuple[Run, int]] = []

    def submit(run: Run) -> None:
        attempts = state.get(run, "attempts", 0) + 1
        # a retry's run may look taken by its own killed attempt for a moment: the worker
        # waits for that to clear (a run trained in a scratch folder has no pid file here)
        if attempts == 1 and running(run, reports):
            state.set(run, state="elsewhere")
            _say(run, "running elsewhere:")
            return
        # known to train elsewhere: claim it now, not once it starts
        if results == "ship" and not claimed.take(run, reports):
            state.set(run, state="elsewhere")
            _say(run, "running elsewhere:")
            return
        shipped = None if results == "shared" else _files(run.dir(reports))
        cell = (run.model, run.scene, run.seed, run.folder, run.sets)
        wait_s = 0.0 if attempts == 1 else RETRY_WAIT_S
        gen = task.remote(
            cell, str(reports), state.id, data_root, flags, results, shipped, poll_s, wait_s
        )
        inflight[gen] = run
        state.set(run, state="queued", attempts=attempts, host=None, node=None)

    def end(run: Run, rc: int, tail: str) -> None:
        claimed.release(run)
        print(f"end {run.model} {run.scene} seed{run.seed}: rc={rc}", flush=True)
        if rc == 0:
            state.set(run, state="done", error=None)
        elif not retryable(run, reports, rc):
            state.set(run, state="diverged", error=tail)
        elif state.get(run, "attempts", 0) <= retries:
            _say(run, "retry")
            submit(run)
            return
        else:
            state.set(run, state="failed", error=tail)
            _say(run, f"failed after {state.get(run, 'attempts')} attempts:")
            print(tail, flush=True)
        finished.append((run, rc))

    for run in todo:
        submit(run)
    try:
        while inflight:
            state.write()
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=HEARTBEAT_S)
            for gen in ready:
                run = inflight[gen]
                try:
                    event = ray.get(next(gen))
                except StopIteration:
                    del inflight[gen]
                    end(run, 1, "the task ended without an exit status")
                    continue
                except ray.exceptions.RayError as e:
                    del inflight[gen]
                    where = state.get(run, "host") or "a worker"
                    end(run, -1, f"{where}: {type(e).__name__}: {str(e).splitlines()[0]}")
                    continue
                kind = event["event"]
                if event.get("files"):
                    _write_back(run.dir(reports), event["files"])
                if kind == "started":
                    state.set(run, state="running", host=event["host"], node=event["node"])
                    if not event["shared"] and not claimed.take(run, reports):
                        # taken here since the task was sent: the other one trains it
                        del inflight[gen]
                        ray.cancel(gen, force=True)
                        state.set(run, state="elsewhere")
                        _say(run, "running elsewhere:")
                        continue
                    how = "resume" if event["resume"] else "start"
                    _say(run, f"{how} on {event['host']} ({event['node'][:8]}):")
                elif kind in ("progress", "files") and event.get("epochs"):
                    state.set(run, epochs=list(event["epochs"]))
                elif kind == "elsewhere":
                    del inflight[gen]
                    state.set(run, state="elsewhere")
                    _say(run, "running elsewhere:")
                elif kind == "exit":
                    del inflight[gen]
                    end(run, int(event["rc"]), event.get("tail", ""))
    finally:
        for gen in inflight:  # an interrupted driver: stop its runs, they resume next time
            try:
                ray.cancel(gen, force=True)
            except Exception:  # best effort on the way out
                pass
        for run in claimed:
            claimed.release(run)
        state.close()
    return finished
