"""The worker processes of ``paper --recompute --jobs N`` (``paper.job_pool``).

The tasks are this module's functions (a spawned worker imports them by name); the
module imports nothing heavy, so its workers start in a fraction of a second.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from trajbench.atomic import atomic_write_text
from trajbench.paper.job_pool import Pool, Task


def _write(path: str, text: str, *, progress) -> str:
    progress(3)
    atomic_write_text(path, text)
    return text


def _die(*, progress) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _fail(*, progress) -> None:
    raise ZeroDivisionError("not a job error")


def _write_slowly(path: str, *, progress) -> None:
    """Stops inside ``atomic_write_text``, its temporary file written, for a minute."""

    def fsync(fd: int) -> None:
        progress(1)
        time.sleep(60)

    os.fsync = fsync  # in the worker only
    atomic_write_text(path, "never")


def test_a_killed_worker_fails_its_task_alone(tmp_path: Path) -> None:
    seen: list[int] = []
    tasks = [
        Task("die", _die),
        Task("crash", _fail),
        *[Task(f"w{i}", _write, (str(tmp_path / f"w{i}"), f"w{i}")) for i in range(3)],
    ]
    with Pool(2) as pool:
        outcomes = {o.task.name: o for o in pool.run(tasks, seen.append)}
    assert outcomes["die"].crashed and "killed by SIGKILL" in outcomes["die"].error
    assert outcomes["crash"].crashed
    assert outcomes["crash"].error == "ZeroDivisionError: not a job error"
    for i in range(3):
        assert outcomes[f"w{i}"].value == f"w{i}" and outcomes[f"w{i}"].error is None
        assert (tmp_path / f"w{i}").read_text() == f"w{i}"
    assert sum(seen) == 9


def test_an_interrupt_ends_the_workers(tmp_path: Path) -> None:
    pool = Pool(2)
    running, written = [], []

    def interrupt(n: int) -> None:  # Ctrl-C while a worker writes its result
        running.extend(w.process for w in pool.workers)
        written.extend(p.name for p in tmp_path.iterdir())
        raise KeyboardInterrupt

    tasks = [Task(f"t{i}", _write_slowly, (str(tmp_path / f"t{i}"),)) for i in range(3)]
    with pytest.raises(KeyboardInterrupt), pool:
        list(pool.run(tasks, interrupt))
    assert len(running) == 2 and not any(p.is_alive() for p in running)
    assert any(name.endswith(".tmp") for name in written)
    assert list(tmp_path.iterdir()) == []  # no result, not even a temporary file
