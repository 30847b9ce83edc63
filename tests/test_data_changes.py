"""Issue 16 item 4: a change to the data is never unnoticed.

The staleness key of `paper --recompute` holds the data files' sha256; `data verify`
names files the manifest does not list; the loaders refuse a manifest split folder with
an extra file instead of reading it as more data.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from helpers import paper_spec
from test_pamela import write_traj
from test_paper import _synthetic_data

from trajbench.cli.cli import main
from trajbench.datasets.pamela import load_pamela
from trajbench.datasets.scenes import load_split, split_files


def test_a_changed_test_file_makes_its_results_stale(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TRAJBENCH_REFERENCE", str(tmp_path / "no-reference"))
    data, reports = tmp_path / "data", tmp_path / "reports"
    _synthetic_data(data)
    paper_spec(reports)
    base = ["paper", "--reports", str(reports), "--data-root", str(data), "--protocols",
            "eth_ucy", "--rows", "constant_velocity", "--metrics", "ade,fde",
            "--no-progress"]  # fmt: skip
    assert main([*base, "--recompute", "--only", "results"]) == 0
    capsys.readouterr()
    assert main([*base, "--dry-run"]) == 0
    assert "eth_ucy/constant_velocity: current" in capsys.readouterr().out
    test_file = data / "eth_ucy" / "eth" / "test" / "eth.txt"
    lines = test_file.read_text().splitlines()
    test_file.write_text("\n".join(lines[: len(lines) // 2]) + "\n")  # half the file
    assert main([*base, "--dry-run"]) == 0
    assert "eth_ucy/constant_velocity: to run" in capsys.readouterr().out
    torch.manual_seed(0)


def _eth_file(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [f"{10 * f}\t{a}\t{0.4 * f + a:.3f}\t{a:.3f}" for f in range(25) for a in (1, 2)]
    path.write_text("\n".join(rows) + "\n")


def test_a_copied_file_in_a_manifest_split_is_refused_not_read(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "eth_ucy" / "hotel" / "test"
    _eth_file(folder / "biwi_hotel.txt")  # the manifest's name (synthetic content)
    single = len(load_split(tmp_path, "hotel", "test"))
    assert single > 0
    shutil.copy(folder / "biwi_hotel.txt", folder / "biwi_hotel_copy.txt")
    with pytest.raises(ValueError, match="biwi_hotel_copy.txt, not in the data manifest"):
        load_split(tmp_path, "hotel", "test")


def test_a_custom_data_set_is_read_as_it_is(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "eth_ucy" / "hotel" / "test"
    _eth_file(folder / "mine.txt")
    _eth_file(folder / "mine2.txt")
    assert [p.name for p in split_files(tmp_path, "hotel", "test")] == ["mine.txt", "mine2.txt"]


def test_an_added_pamela_run_is_refused(tmp_path: Path):
    full = range(0, 150)
    write_traj(tmp_path / "pamela/S4/run1/traj.txt", {1: full, 2: full, 5: full}, robot=1)
    assert len(load_pamela(tmp_path / "pamela", scenarios=["S4"]).windows) == 1
    shutil.copytree(tmp_path / "pamela/S4/run1", tmp_path / "pamela/S4/run9")
    with pytest.raises(ValueError, match="run9/traj.txt, not in the data manifest"):
        load_pamela(tmp_path / "pamela", scenarios=["S4"])


def test_verify_names_extra_files(tmp_path: Path, capsys):
    _eth_file(tmp_path / "eth_ucy" / "hotel" / "test" / "biwi_hotel_copy.txt")
    write_traj(tmp_path / "pamela/S4/run9/traj.txt", {1: range(0, 150)})
    (tmp_path / "eth_ucy" / "LICENSE").write_text("MIT\n")
    rc = main(["data", "verify", "--data-root", str(tmp_path)])
    out = capsys.readouterr()
    assert rc == 1
    lines = {tuple(line.split()) for line in out.out.splitlines()}
    assert ("eth_ucy/hotel/test/biwi_hotel_copy.txt", "extra") in lines
    assert ("pamela/S4/run9/traj.txt", "extra") in lines
    assert ("eth_ucy/LICENSE", "ignored") in lines  # listed, but no loader reads it
    assert "not in the manifest" in out.err


def test_verify_reports_an_unreadable_file_in_one_line(tmp_path: Path, capsys, monkeypatch):
    from trajbench.datasets import fetch

    _eth_file(tmp_path / "eth_ucy" / "hotel" / "test" / "biwi_hotel.txt")
    real = fetch.file_sha256

    def refuse(path):
        if Path(path).name == "biwi_hotel.txt":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(fetch, "file_sha256", refuse)
    assert main(["data", "verify", "--data-root", str(tmp_path), "--only", "eth_ucy"]) == 1
    out = capsys.readouterr()
    assert ("eth_ucy/hotel/test/biwi_hotel.txt", "unreadable") in {
        tuple(line.split()) for line in out.out.splitlines()
    }
    assert "Traceback" not in out.err
