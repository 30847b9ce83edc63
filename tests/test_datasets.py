"""Described datasets (issue 24): the shipped descriptions, the registry, delimiters, and
ETH/UCY read exactly as before."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_root import synthetic_root, write_scene_file

from trajbench.datasets import registry
from trajbench.datasets.cache import cache_key, cache_path
from trajbench.datasets.check import check_dataset
from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.parse import parse_trajectory
from trajbench.datasets.scenes import SCENES, load_split, split_files
from trajbench.datasets.windows import DEFAULT_PARAMS

FIXED = """name = "mylab"
layout = "fixed_split"
frame_step = 10
frame_rate = 25.0
units = "m"
delimiter = "{delimiter}"
"""


def fixed_root(root: Path, delimiter: str = "whitespace", name: str = "mylab") -> Path:
    folder = root / "lab"
    for j, split in enumerate(("train", "val", "test")):
        write_scene_file(folder / split / f"{split}.txt", 40 + j)
    (folder / "dataset.toml").write_text(FIXED.format(delimiter=delimiter).replace("mylab", name))
    return root


def test_shipped_descriptions():
    by_name = {d.name: d for d in registry.shipped()}
    assert list(by_name) == ["eth_ucy", "sdd"]
    eth = by_name["eth_ucy"].description
    assert eth.scenes == SCENES and eth.layout == "leave_one_out"
    assert (eth.frame_step, eth.units, eth.delimiter) == (10, "m", "whitespace")
    sdd = by_name["sdd"].description
    assert sdd.scenes == ("sdd",) and sdd.layout == "fixed_split" and sdd.frame_step == 12
    assert eth.interval_s == pytest.approx(0.4) and sdd.interval_s == pytest.approx(0.4)
    assert by_name["sdd"].split_folder("R", "sdd", "val") == Path("R/sdd/val")
    assert by_name["eth_ucy"].split_folder("R", "zara1", "test") == Path("R/eth_ucy/zara1/test")


def test_eth_ucy_cache_entries_keep_their_names_and_keys():
    """The window cache of ETH/UCY moves only with its code version (v4: the unrounded
    float64 positions for Social-Implicit); the whitespace reader adds nothing."""
    sha = "cf8d3fd342a15f409ebc2a1fc76b91a0f06390bd21f1e11410f3859331ab082b"
    assert cache_path("biwi_eth.txt", sha, DEFAULT_PARAMS).name == (
        "biwi_eth-cf8d3fd342a1-obs8-pred12-min2-span-v4.pt"
    )
    assert cache_key(sha, DEFAULT_PARAMS) == {
        "sha256": sha, "obs_len": 8, "pred_len": 12, "min_agents": 2, "strict": False,
        "code_version": 4,
    }  # fmt: skip
    assert cache_key(sha, DEFAULT_PARAMS, "comma")["delimiter"] == "comma"
    assert cache_path("a.txt", sha, DEFAULT_PARAMS, "comma").name.endswith("-span-comma-v4.pt")


@pytest.mark.parametrize(
    ("delimiter", "sep"), [("tab", "\t"), ("space", " "), ("comma", ","), ("comma", " , ")]
)
def test_delimiters_read_the_same_table(delimiter, sep):
    rows = [["0", "1", "1.5", "-2"], ["10.0", "1.0", "1.25", "-2.5"], ["0", "2", "3", "4e-1"]]
    base = parse_trajectory("\n".join("\t".join(r) for r in rows), "a.txt")
    text = "\n".join(sep.join(r) for r in rows) + "\n"
    np.testing.assert_array_equal(parse_trajectory(text, "a.txt", delimiter), base)
    if delimiter != "space":  # a space inside a field is no separator for tab or comma
        bad = text.replace("1.5", "1 .5")
        with pytest.raises(DataFormatError, match=r"a.txt:1: x = '1 \.5' is not a plain number"):
            parse_trajectory(bad, "a.txt", delimiter)
    with pytest.raises(DataFormatError, match=r"a.txt:1: 1 columns .*expected 4"):
        parse_trajectory("0;1;2;3\n", "a.txt", delimiter)


def test_a_fixed_split_dataset_is_a_scene(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = fixed_root(synthetic_root(tmp_path / "data"))
    assert registry.scene_names(root) == (*SCENES, "sdd", "mylab")
    assert registry.find_scene("mylab", root).folder == "lab"
    assert registry.expand("eth_ucy", root) == SCENES
    assert [p.name for p in split_files(root, "mylab", "val")] == ["val.txt"]
    windows = load_split(root, "mylab", "test")
    assert windows and windows[0].source == "lab/test/test.txt"
    assert {s for _, s, _ in check_dataset(root, registry.find_scene("mylab", root))} == {"ok"}
    with pytest.raises(ValueError, match=r"unknown scene 'mylb' under .*did you mean 'mylab'"):
        registry.find_scene("mylb", root)


def test_comma_files_give_the_windows_of_tab_files(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    tab = fixed_root(tmp_path / "tab")
    comma = fixed_root(tmp_path / "comma", "comma")
    for p in (comma / "lab").glob("*/*.txt"):
        p.write_text(p.read_text().replace("\t", ","))
    for _ in range(2):  # built, then from the cache
        a, b = load_split(tab, "mylab", "train"), load_split(comma, "mylab", "train")
        assert len(a) == len(b) > 0
        for wa, wb in zip(a, b, strict=True):
            assert torch.equal(wa.positions, wb.positions) and wa.agent_ids == wb.agent_ids
    with pytest.raises(DataFormatError, match="1 columns"):  # tab files, described as comma
        load_split(fixed_root(tmp_path / "wrong", "comma"), "mylab", "train", use_cache=False)


def test_a_leave_one_out_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    for i, scene in enumerate(("north", "south")):
        for j, split in enumerate(("train", "val", "test")):
            write_scene_file(root / "campus" / scene / split / f"{scene}.txt", 3 * i + j)
    (root / "campus" / "dataset.toml").write_text(
        FIXED.format(delimiter="tab").replace('"mylab"', '"campus"')
        .replace("fixed_split", "leave_one_out") + 'scenes = ["north", "south"]\n'
    )  # fmt: skip
    assert registry.expand("campus", root) == ("north", "south")
    assert load_split(root, "south", "val")[0].source == "campus/south/val/south.txt"
    (root / "campus" / "north" / "val" / "north.txt").unlink()
    (root / "campus" / "north" / "val").rmdir()
    with pytest.raises(FileNotFoundError, match=r"<root>/campus/<scene>/\{train,val,test\}"):
        split_files(root, "north", "val")


def test_clashing_names_name_the_later_description(tmp_path):
    root = fixed_root(tmp_path, name="hotel")
    with pytest.raises(DataFormatError, match=r"lab/dataset.toml:1: 'hotel' is already a scene"):
        registry.datasets(root)
    root = fixed_root(tmp_path / "b", name="sdd")
    with pytest.raises(DataFormatError, match="already a scene or dataset of trajbench/"):
        registry.datasets(root)


def test_a_broken_description_is_one_line_everywhere(tmp_path, monkeypatch, capsys):
    from trajbench.cli.cli import main

    root = fixed_root(tmp_path / "data")
    (root / "lab" / "dataset.toml").write_text(FIXED.replace("fixed_split", "fixed-split"))
    monkeypatch.setenv("TRAJBENCH_DATA", str(root))
    expected = "dataset.toml:2: layout = 'fixed-split' (did you mean 'fixed_split'?); expected"
    for argv in (
        ["data", "verify"],
        ["eval", "--model", "constant_velocity", "--scenes", "mylab", "--no-progress"],
        ["train", "--model", "social_stgcnn", "--scene", "mylab", "--out", str(tmp_path / "r")],
        ["export-windows", "--scene", "mylab", "--out", str(tmp_path / "w")],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], (argv, err)


def test_a_missing_or_bad_file_fails_data_verify(tmp_path, capsys):
    from trajbench.cli.cli import main

    root = fixed_root(tmp_path / "data")
    (root / "lab" / "val" / "val.txt").write_text("0\t1\t0\t0\n7\t1\t1\t1\n")
    os.remove(root / "lab" / "test" / "test.txt")
    assert main(["data", "verify", "--data-root", str(root), "--only", "mylab"]) == 1
    captured = capsys.readouterr()
    assert "lab/train/train.txt  ok" in captured.out.replace("   ", "  ")
    assert "val.txt:2: frame 7 is 7 after frame 0; expected frame numbers a multiple of" in (
        captured.err
    )
    assert "split folder" in captured.err and "has no .txt files" in captured.err
    assert main(["data", "verify", "--data-root", str(root), "--only", "nope"]) == 2


@pytest.fixture(autouse=True)
def forget_the_last_root():
    """A test's data root must not be the next test's (``registry.resolve_data_root``)."""
    before = list(registry._last_root)
    yield
    registry._last_root[:] = before


def _real_root() -> Path:
    root = Path(os.environ.get("TRAJBENCH_DATA", "data"))
    if not (root / "eth_ucy").is_dir() or not (root / "sdd").is_dir():
        pytest.skip("real data not available (set TRAJBENCH_DATA)")
    return root


@pytest.mark.data
def test_eth_ucy_windows_are_those_of_the_fixed_layout(tmp_path, monkeypatch):
    """Every ETH/UCY split, read through its description, equals the files of
    ``eth_ucy/<scene>/<split>/`` cut directly (what the loader did before descriptions)."""
    from trajbench.datasets.parse import read_trajectory_file
    from trajbench.datasets.windows import window_table

    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = _real_root()
    for scene in SCENES:
        for split in ("train", "val", "test"):
            files = sorted((root / "eth_ucy" / scene / split).glob("*.txt"))
            assert split_files(root, scene, split) == files
            got = load_split(root, scene, split)
            want = [w for f in files for w in window_table(read_trajectory_file(f)).to_windows(
                f.relative_to(root).as_posix())]  # fmt: skip
            assert len(got) == len(want) > 0
            for a, b in zip(got, want, strict=True):
                assert a.source == b.source and a.start_frame == b.start_frame
                assert a.agent_ids == b.agent_ids
                assert torch.equal(a.positions, b.positions) and torch.equal(a.rel, b.rel)


@pytest.mark.data
def test_sdd_is_one_fixed_split_of_31_videos(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    root = _real_root()
    counts = {}
    for split in ("train", "val", "test"):
        files = split_files(root, "sdd", split)
        assert len(files) == 31 and files[0].parent == root / "sdd" / split
        counts[split] = len(load_split(root, "sdd", split))
    # windows of 8 + 12 frames with >= 2 agents, cut as for ETH/UCY
    assert counts == {"train": 1237, "val": 119, "test": 292}
    desc = registry.find_scene("sdd", root).description
    table = parse_trajectory((root / "sdd/test/bookstore_0.txt").read_bytes(), "b.txt")
    assert np.all(np.mod(np.diff(np.unique(table[:, 0])), desc.frame_step) == 0)


def test_an_extra_sdd_file_is_refused_and_listed(tmp_path):
    from trajbench.datasets.fetch import verify

    folder = tmp_path / "sdd" / "train"
    folder.mkdir(parents=True)
    write_scene_file(folder / "bookstore_0.txt", 1)
    write_scene_file(folder / "bookstore_0_copy.txt", 1)
    with pytest.raises(ValueError, match="bookstore_0_copy.txt, not in the data manifest"):
        split_files(tmp_path, "sdd", "train")
    status = dict(verify(tmp_path, only="sdd"))
    assert status["sdd/train/bookstore_0_copy.txt"] == "extra"
    assert status["sdd/train/bookstore_0.txt"] == "mismatch"
    assert status["sdd/test/nexus_9.txt"] == "missing"
