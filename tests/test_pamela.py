"""The PAMELA loader: header, robot node, counts; real-data checks are marked ``data``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from trajbench.datasets.batch import collate
from trajbench.datasets.errors import DataFormatError
from trajbench.datasets.pamela import load_pamela, read_traj, traj_windows

HEADER = "# ids = {n}\n# Robot id = {robot}\n#id frame x/m y/m z/m\n"


def write_traj(path: Path, tracks: dict[int, range], robot: int = -1) -> Path:
    """Linear tracks, agent i at (i + 0.01 f, -0.02 f i) in frame f."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [
        f"{i} {f} {i + 0.01 * f:.3f} {-0.02 * f * i:.3f} 0" for i, fr in tracks.items() for f in fr
    ]
    path.write_text(HEADER.format(n=len(tracks), robot=robot) + "\n".join(rows) + "\n")
    return path


@pytest.fixture
def root(tmp_path: Path) -> Path:
    full = range(0, 150)  # 30 grid steps: 11 windows
    write_traj(tmp_path / "S1/run1/traj.txt", {1: full, 2: full, 3: range(0, 60)})
    write_traj(tmp_path / "S4/run1/traj.txt", {1: full, 2: full, 5: full}, robot=1)
    write_traj(tmp_path / "S4/run2/traj.txt", {1: range(0, 120), 2: full, 3: full}, robot=1)
    return tmp_path


def test_header_and_tracks(root: Path) -> None:
    traj = read_traj(root / "S4/run1/traj.txt")
    assert traj.robot_id == 1 and traj.num_ids == 3
    assert [a for a, _, _ in traj.tracks()] == [1, 2, 5]
    assert read_traj(root / "S1/run1/traj.txt").robot_id is None


def test_robot_node_in_graph_and_not_scored(root: Path) -> None:
    ps = load_pamela(root, scenarios=("S4",))
    w = ps.windows["S4/run1"][0]
    assert w.agent_ids == (1, 2, 5) and w.scored.tolist() == [False, True, True]
    batch = collate([w])
    assert batch.mask[0].all() and batch.scored[0].tolist() == [False, True, True]
    off_diag = batch.laplacian[0, 1:, 0, 1:]  # robot row, frames with motion
    assert (off_diag != 0).all()
    expected = torch.tensor([[1 + 0.05 * k, -0.1 * k] for k in range(20)])
    torch.testing.assert_close(w.positions[:, 0], expected, atol=1e-5, rtol=0)


def test_without_robot_same_windows(root: Path) -> None:
    with_robot = load_pamela(root, scenarios=("S4",))
    without = load_pamela(root, scenarios=("S4",), include_robot=False)
    for name, ws in with_robot.windows.items():
        other = without.windows[name]
        assert [w.start_frame for w in ws] == [w.start_frame for w in other]
        assert all(1 not in w.agent_ids and bool(w.scored.all()) for w in other)
    assert without.scenario_counts("S4").robot_windows == 0


def test_s1_has_no_robot_and_counts(root: Path) -> None:
    ps = load_pamela(root, scenarios=("S1", "S4"))
    assert list(ps.windows) == ["S1/run1", "S4/run1", "S4/run2"] and ps.scenarios() == ["S1", "S4"]
    assert ps.robot_ids == {"S1/run1": None, "S4/run1": 1, "S4/run2": 1}
    s1 = ps.counts["S1/run1"]
    assert (s1.windows, s1.robot_windows, s1.scored_agents) == (11, 0, 22)
    assert (s1.tracks, s1.tracks_too_short, s1.partial_agent_windows) == (3, 1, 11)
    run2 = ps.counts["S4/run2"]  # robot tracked for 24 steps: in 5 of the 11 windows
    assert (run2.windows, run2.robot_windows, run2.scored_agents) == (11, 5, 22)
    assert ps.scenario_counts("S4").windows == 22 == len(ps.scenario_windows("S4"))


def test_interpolate_matches_decimate(root: Path) -> None:
    traj = read_traj(root / "S4/run1/traj.txt")
    a, ca = traj_windows(traj, method="decimate")
    b, cb = traj_windows(traj, method="interpolate")
    assert ca == cb and [w.start_frame for w in a] == [w.start_frame for w in b] == [
        5.0 * k for k in range(11)
    ]
    assert all(torch.equal(x.positions, y.positions) for x, y in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="method"):
        traj_windows(traj, method="nearest")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        ("# Robot id = 1\n1 0 0 0 0\n", None, "no '# ids = N'"),
        ("# ids = 1\n1 0 0 0 0\n", None, "no '# Robot id = R'"),
        ("# ids = x\n# Robot id = 1\n1 0 0 0 0\n", 1, "not an integer"),
        ("# ids = 2\n# Robot id = -1\n1 0 0 0 0\n", 1, "header says 2 ids"),
        ("# ids = 1\n# Robot id = 4\n1 0 0 0 0\n", 2, "robot id 4 has no rows"),
        ("# ids = 1\n# Robot id = -1\n1 0 0 0 0\n1 1 0 0\n", 4, "4 fields"),
        ("# ids = 1\n# Robot id = -1\n1 0 0 0 0\n1 1 nan 0 0\n", 4, "x = 'nan'"),
        ("# ids = 1\n# Robot id = -1\n1 0 0 0 0\n1 1 a 0 0\n", 4, "x = 'a'"),
        ("# ids = 1\n# Robot id = -1\n1 0.5 0 0 0\n", 3, "frame is '0.5'; expected a whole number"),
        ("# ids = 1\n# Robot id = -1\n1 0 0 0 0\n\n1 0 1 1 0\n", 5, "second row for frame 0"),
        ("# ids = 1\n# ids = 1\n", 2, "second 'ids' header"),
        ("# ids = 1\n# Robot id = -1\n", None, "no data rows"),
    ],
)
def test_format_errors(tmp_path: Path, text: str, line: int | None, problem: str) -> None:
    path = tmp_path / "traj.txt"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=problem) as err:
        read_traj(path)
    assert err.value.path == str(path) and err.value.line == line and err.value.expected


def test_missing_scenario_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="S2/run"):
        load_pamela(tmp_path, scenarios=("S2",))


def pamela_root() -> Path:
    root = Path(os.environ.get("TRAJBENCH_DATA", "/nonexistent")) / "pamela"
    if not root.is_dir():
        pytest.skip("needs TRAJBENCH_DATA with pamela/")
    return root


@pytest.fixture(scope="module")
def real() -> dict[str, object]:
    root = pamela_root()
    return {m: load_pamela(root, method=m) for m in ("decimate", "interpolate")}


@pytest.mark.data
def test_real_counts_and_robot(real) -> None:
    ps = real["decimate"]
    expected = {"S1": (201, 5628), "S2": (204, 5148), "S3": (198, 5148), "S4": (250, 6750)}
    got = {
        s: (ps.scenario_counts(s).windows, ps.scenario_counts(s).scored_agents)
        for s in ps.scenarios()
    }
    assert got == expected
    for name, windows in ps.windows.items():
        robot = ps.robot_ids[name]
        assert (robot is None) == name.startswith("S1/")
        assert ps.counts[name].robot_windows == (0 if robot is None else len(windows))
        for w in windows:
            assert list(w.agent_ids) == sorted(w.agent_ids)
            unscored = [a for a, s in zip(w.agent_ids, w.scored.tolist(), strict=True) if not s]
            assert unscored == ([] if robot is None else [robot])


@pytest.mark.data
def test_real_interpolate_matches_decimate(real) -> None:
    a, b = real["decimate"], real["interpolate"]
    assert a.counts == b.counts
    for name in a.windows:
        for x, y in zip(a.windows[name], b.windows[name], strict=True):
            assert x.agent_ids == y.agent_ids and x.start_frame == y.start_frame
            torch.testing.assert_close(x.positions, y.positions, atol=1e-5, rtol=0)


@pytest.mark.data
def test_real_decimation_takes_every_fifth_frame(real) -> None:
    traj = read_traj(pamela_root() / "S4/run1/traj.txt")
    w = real["decimate"].windows["S4/run1"][3]
    agent = w.agent_ids[4]
    rows = traj.ids == agent
    frames = np.arange(w.start_frame, w.start_frame + 100, 5)
    xy = traj.xy[rows][np.searchsorted(traj.frames[rows], frames)]
    np.testing.assert_allclose(w.positions[:, 4].numpy(), xy, atol=1e-6)
