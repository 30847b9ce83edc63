"""``trajbench data fetch|verify``, the manifest and the data-root lookup; no network."""

from __future__ import annotations

import hashlib
import io
import os
import re
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from trajbench.cli import cli
from trajbench.cli.cli import main
from trajbench.datasets import fetch as fetch_mod
from trajbench.datasets.fetch import FetchError, ManifestEntry, fetch, load_manifest, verify
from trajbench.datasets.scenes import resolve_data_root

FILES = {"eth_ucy/eth/test/a.txt": b"1\t1\t0\t0\n", "pamela/S1/run1/traj.txt": b"# r\n"}
URL = "https://example.invalid/"


@pytest.fixture(autouse=True)
def only_data_command(monkeypatch):
    """Keep these tests independent of the other sub-command modules."""
    monkeypatch.setattr(cli, "COMMANDS", {"data": "trajbench.cli.data_cmd"})


@pytest.fixture
def tiny_manifest(monkeypatch):
    entries = [
        ManifestEntry(p, p.split("/")[0], URL + p, hashlib.sha256(b).hexdigest())
        for p, b in FILES.items()
    ]

    def load(only=None):
        return [e for e in entries if only is None or e.group == only]

    monkeypatch.setattr(fetch_mod, "load_manifest", load)
    return entries


@pytest.fixture
def offline(monkeypatch):
    def urlopen(url, timeout=None):
        raise urllib.error.URLError("[Errno -2] Name or service not known")

    monkeypatch.setattr(urllib.request, "urlopen", urlopen)


@pytest.fixture
def fake_server(monkeypatch):
    served = {URL + p: b for p, b in FILES.items()}
    monkeypatch.setattr(
        urllib.request, "urlopen", lambda url, timeout=None: io.BytesIO(served[url])
    )
    return served


def test_manifest_is_complete_and_well_formed():
    entries = load_manifest()
    assert len({e.path for e in entries}) == len(entries) == 94 + 93
    assert {e.group for e in entries} == {"eth_ucy", "pamela", "sdd"}
    for e in entries:
        assert re.fullmatch(r"[0-9a-f]{64}", e.sha256)
        if e.group == "eth_ucy":
            assert e.url == (
                "https://raw.githubusercontent.com/abduallahmohamed/Social-STGCNN/master/datasets/"
                + e.path.removeprefix("eth_ucy/")
            )
        elif e.group == "sdd":  # pinned to the commit the shared copy came from
            assert e.url == (
                "https://raw.githubusercontent.com/abduallahmohamed/Social-Implicit/"
                "20d8bd6792bcbc595b1f8515621184f537b76449/datasets/" + e.path
            )
        else:
            assert e.url.startswith("https://raw.githubusercontent.com/akaimody123/PAMELA_dataset/")
    assert len(load_manifest("pamela")) == 20
    sdd = load_manifest("sdd")  # 31 videos, each in train/, val/ and test/
    assert len(sdd) == 93
    assert {e.path.split("/")[1] for e in sdd} == {"train", "val", "test"}
    with pytest.raises(ValueError, match="unknown data group"):
        load_manifest("sdd2")


def test_verify_ok_missing_mismatch(tmp_path, tiny_manifest, capsys):
    (tmp_path / "eth_ucy/eth/test").mkdir(parents=True)
    (tmp_path / "eth_ucy/eth/test/a.txt").write_bytes(FILES["eth_ucy/eth/test/a.txt"])
    assert dict(verify(tmp_path)) == {
        "eth_ucy/eth/test/a.txt": "ok",
        "pamela/S1/run1/traj.txt": "missing",
    }
    assert main(["data", "verify", "--data-root", str(tmp_path), "--only", "eth_ucy"]) == 0
    assert main(["data", "verify", "--data-root", str(tmp_path)]) == 1
    (tmp_path / "eth_ucy/eth/test/a.txt").write_bytes(b"changed\n")
    assert main(["data", "verify", "--data-root", str(tmp_path)]) == 1
    out = capsys.readouterr()
    assert re.search(r"eth_ucy/eth/test/a.txt\s+mismatch", out.out)
    assert re.search(r"pamela/S1/run1/traj.txt\s+missing", out.out)
    assert "trajbench data fetch" in out.err


def test_verify_missing_root_is_a_clear_error(tmp_path, capsys):
    assert main(["data", "verify", "--data-root", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "--data-root" in err and "TRAJBENCH_DATA" in err and "trajbench data fetch" in err


def test_fetch_offline_names_the_url(tmp_path, tiny_manifest, offline, capsys):
    with pytest.raises(FetchError, match=re.escape(URL + "eth_ucy/eth/test/a.txt")) as info:
        fetch(tmp_path / "root")
    assert "--data-root" in str(info.value)
    assert main(["data", "fetch", "--data-root", str(tmp_path / "root")]) == 1
    err = capsys.readouterr().err
    assert "could not download https://example.invalid/" in err and "--data-root" in err
    assert not (tmp_path / "root" / "eth_ucy/eth/test/a.txt").exists()


def test_fetch_real_manifest_offline_touches_no_network(tmp_path, offline):
    with pytest.raises(FetchError, match="raw.githubusercontent.com/akaimody123/PAMELA_dataset"):
        fetch(tmp_path, only="pamela")


def test_fetch_downloads_verifies_and_skips_present(tmp_path, tiny_manifest, fake_server):
    assert fetch(tmp_path) == [(p, "downloaded") for p in FILES]
    assert all((tmp_path / p).read_bytes() == b for p, b in FILES.items())
    assert {s for _, s in verify(tmp_path)} == {"ok"}
    (tmp_path / "pamela/S1/run1/traj.txt").write_bytes(b"edited\n")
    assert dict(fetch(tmp_path)) == {
        "eth_ucy/eth/test/a.txt": "present",
        "pamela/S1/run1/traj.txt": "replaced",
    }
    assert main(["data", "fetch", "--data-root", str(tmp_path), "--only", "pamela"]) == 0


def test_fetch_rejects_a_checksum_mismatch(tmp_path, tiny_manifest, fake_server):
    fake_server[URL + "eth_ucy/eth/test/a.txt"] = b"tampered\n"
    with pytest.raises(FetchError, match="sha256 mismatch.*nothing written"):
        fetch(tmp_path)
    assert not (tmp_path / "eth_ucy/eth/test/a.txt").exists()


def test_resolve_data_root_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJBENCH_DATA", str(tmp_path))
    assert resolve_data_root(None) == tmp_path
    other = tmp_path / "other"
    other.mkdir()
    assert resolve_data_root(str(other)) == other
    monkeypatch.delenv("TRAJBENCH_DATA")
    monkeypatch.chdir(tmp_path)
    assert resolve_data_root(None, must_exist=False) == Path("data")
    with pytest.raises(FileNotFoundError, match=r"data .*--data-root.*TRAJBENCH_DATA.*data fetch"):
        resolve_data_root(None)


@pytest.mark.data
def test_verify_real_data_on_a_tmp_copy(tmp_path, capsys):
    src = os.environ.get("TRAJBENCH_DATA")
    if not src or not (Path(src) / "SHA256SUMS").is_file():
        pytest.skip("real data not available (set TRAJBENCH_DATA)")
    shutil.copytree(src, tmp_path / "d")
    root = tmp_path / "d"
    sums = dict(line.split()[::-1] for line in (root / "SHA256SUMS").read_text().splitlines())
    assert {e.path: e.sha256 for e in load_manifest()} == {
        p.removeprefix("./"): s for p, s in sums.items()
    }
    assert main(["data", "verify", "--data-root", str(root)]) == 0
    (root / "eth_ucy/hotel/test/biwi_hotel.txt").write_text("1\t1\t0\t0\n")
    (root / "pamela/S4/run5/traj.txt").unlink()
    assert main(["data", "verify", "--data-root", str(root)]) == 1
    out = capsys.readouterr().out
    assert re.search(r"biwi_hotel.txt\s+mismatch", out) and re.search(
        r"S4/run5/traj.txt\s+missing", out
    )
    assert "185 ok" in out  # 187 manifest files, one changed, one removed
