"""Issue 16 item 9: atomic writes keep a file's mode and write through a symlink."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from trajbench.atomic import atomic_write_json, atomic_write_text


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_an_existing_file_keeps_its_mode(tmp_path: Path) -> None:
    path = tmp_path / "result.json"
    path.write_text("{}")
    os.chmod(path, 0o644)
    atomic_write_json(path, {"a": 1})
    assert _mode(path) == 0o644 and path.read_text().startswith("{")


def test_a_new_file_gets_the_umask_mode_not_0600(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "new.md", "x\n")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "new.md") == 0o644


def test_a_symlinked_output_is_written_through(tmp_path: Path) -> None:
    real = tmp_path / "store" / "real.json"
    real.parent.mkdir()
    real.write_text("old")
    os.chmod(real, 0o640)
    link = tmp_path / "out.json"
    link.symlink_to(real)
    atomic_write_text(link, "new\n")
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text() == "new\n" and _mode(real) == 0o640
    assert not [p for p in real.parent.iterdir() if p.name.startswith(".")]  # no temp left


def test_a_bad_output_is_refused_before_the_evaluation(tmp_path: Path, monkeypatch, capsys):
    import trajbench.bench.run_eval as run_eval_mod
    import trajbench.datasets.scenes as scenes_mod
    from trajbench.cli.cli import main

    def no_work(*a, **kw):
        raise AssertionError("evaluated before checking --output")

    # eval imports its work lazily (issue 23): stub it where it is looked up
    monkeypatch.setattr(run_eval_mod, "run_eval", no_work)
    monkeypatch.setattr(scenes_mod, "load_split", no_work)
    (tmp_path / "a_file").write_text("")
    for bad in (tmp_path, tmp_path / "a_file" / "out.json"):
        argv = ["eval", "--model", "constant_velocity", "--output", str(bad), "--no-progress"]
        assert main([*argv, "--data-root", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(bad) in err
