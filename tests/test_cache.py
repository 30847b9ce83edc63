"""The window cache: keyed on its inputs, named for them, atomic, and never trusted blindly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.datasets import cache
from trajbench.datasets.cache import cache_path, cache_root, cached_window_table, file_sha256
from trajbench.datasets.scenes import load_split
from trajbench.datasets.windows import WindowParams

FRAMES = range(0, 250, 10)


def write_scene(path, shift: float = 0.0) -> None:
    rows = [
        f"{f}\t{a}\t{a + 0.1 * k + shift}\t{-0.05 * k}"
        for a in (1, 2)
        for k, f in enumerate(FRAMES)
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture
def scene_file(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "data" / "eth_ucy" / "eth" / "test" / "toy.txt"
    write_scene(path)
    return path


def entries(tmp_path):
    return sorted(p.name for p in (tmp_path / "cache" / "windows").glob("*"))


def forbid_parsing(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("parsed although a valid cache entry exists")

    monkeypatch.setattr(cache, "parse_trajectory", boom)


def same(a, b) -> bool:
    return all(torch.equal(getattr(a, n), getattr(b, n)) for n in cache._TENSORS)


def test_root_from_env_else_home(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_CACHE", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c"
    monkeypatch.delenv("TRAJBENCH_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_root() == tmp_path / ".cache" / "trajbench"


def test_path_names_what_made_it(scene_file):
    sha = file_sha256(scene_file)
    p = cache_path(scene_file.name, sha, WindowParams(8, 12, 2, strict=True))
    assert p.name == f"toy-{sha[:12]}-obs8-pred12-min2-strict-v{cache.CODE_VERSION}.pt"
    assert "-span-" in cache_path("toy.txt", sha, WindowParams()).name


def test_second_load_comes_from_cache(scene_file, tmp_path, monkeypatch):
    first = cached_window_table(scene_file)
    assert len(first) == 6 and len(entries(tmp_path)) == 1
    forbid_parsing(monkeypatch)
    assert same(cached_window_table(scene_file), first)
    ws = load_split(tmp_path / "data", "eth", "test")
    assert len(ws) == 6 and ws[0].source == "eth_ucy/eth/test/toy.txt"


def test_entry_loads_with_weights_only_and_holds_plain_data(scene_file):
    cached_window_table(scene_file)
    (path,) = (cache_root() / "windows").glob("*.pt")
    entry = torch.load(path, weights_only=True)
    assert entry["key"]["sha256"] == file_sha256(scene_file)
    assert {k for k, v in entry.items() if isinstance(v, torch.Tensor)} == set(cache._TENSORS)


def test_every_input_is_part_of_the_key(scene_file, tmp_path, monkeypatch):
    cached_window_table(scene_file)
    cached_window_table(scene_file, WindowParams(strict=True))
    cached_window_table(scene_file, WindowParams(min_agents=1))
    cached_window_table(scene_file, WindowParams(obs_len=4, pred_len=6))
    monkeypatch.setattr(cache, "CODE_VERSION", cache.CODE_VERSION + 1)
    cached_window_table(scene_file)
    assert len(entries(tmp_path)) == 5
    write_scene(scene_file, shift=1.0)  # new bytes, new sha
    table = cached_window_table(scene_file)
    assert len(entries(tmp_path)) == 6
    assert table.positions[0, 0, 0].item() == pytest.approx(2.0)


@pytest.mark.parametrize(
    "damage",
    [
        lambda p: p.write_bytes(b"not a torch file"),
        lambda p: p.write_bytes(p.read_bytes()[:100]),
        lambda p: p.write_bytes(b""),
    ],
    ids=["garbage", "truncated", "empty"],
)
def test_corrupt_entry_is_rebuilt(scene_file, damage):
    good = cached_window_table(scene_file)
    (path,) = (cache_root() / "windows").glob("*.pt")
    damage(path)
    with pytest.warns(UserWarning, match="rebuilding cache entry"):
        again = cached_window_table(scene_file)
    assert same(again, good)
    assert torch.load(path, weights_only=True)["key"]["sha256"] == file_sha256(scene_file)


def test_foreign_or_inconsistent_entry_is_rebuilt(scene_file):
    good = cached_window_table(scene_file)
    (path,) = (cache_root() / "windows").glob("*.pt")
    entry = torch.load(path, weights_only=True)
    torch.save({**entry, "key": {**entry["key"], "sha256": "0" * 64}}, path)
    with pytest.warns(UserWarning, match="key mismatch"):
        assert same(cached_window_table(scene_file), good)
    torch.save({**entry, "counts": entry["counts"] + 1}, path)
    with pytest.warns(UserWarning, match="counts"):
        assert same(cached_window_table(scene_file), good)


def test_rebuild_flag_and_no_cache(scene_file, tmp_path, monkeypatch):
    calls = []
    real = cache.parse_trajectory
    monkeypatch.setattr(cache, "parse_trajectory", lambda *a: calls.append(1) or real(*a))
    cached_window_table(scene_file)
    cached_window_table(scene_file)
    cached_window_table(scene_file, rebuild=True)
    assert len(calls) == 2
    (tmp_path / "cache" / "windows" / entries(tmp_path)[0]).unlink()
    cached_window_table(scene_file, use_cache=False)
    assert entries(tmp_path) == []


def test_write_is_atomic_and_unwritable_cache_only_warns(scene_file, tmp_path, monkeypatch):
    cached_window_table(scene_file)
    assert all(not n.startswith(".") for n in entries(tmp_path))

    def fail(*a, **k):
        raise PermissionError("read-only")

    monkeypatch.setattr(cache, "atomic_write_bytes", fail)
    with pytest.warns(UserWarning, match="could not write cache entry"):
        table = cached_window_table(scene_file, WindowParams(min_agents=1))
    assert np.isfinite(table.positions.numpy()).all() and len(table) == 6
