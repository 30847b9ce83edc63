"""Every real window's inputs, graphs and official-checkpoint outputs equal upstream's.

The reference side starts from the raw files, as upstream's ``TrajectoryDataset`` does:
``float()`` per field into float64, ``np.around(..., 4)``, displacements subtracted in
float64 and cast once to float32, ``anorm``'s float32 squares with a float64 square root
and its exact-zero test, networkx's ``normalized_laplacian_matrix``. Only the windows'
identities (file, start frame, agent ids) come from trajbench, so a bug on the input side
(how positions become displacements) shows up here; the existing reference tests feed
both sides the same displacements and cannot see one.
"""

from __future__ import annotations

import math
import os
from functools import cache
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
import torch
from upstream_reference import RefSocialSTGCNN

from trajbench.datasets.batch import collate
from trajbench.datasets.scenes import SCENES, load_split
from trajbench.datasets.window import OBS_LEN, SEQ_LEN, Window
from trajbench.models.registry import create_model

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("TRAJBENCH_DATA", ROOT.parent / "shared" / "data"))
OFFICIAL = ROOT.parent / "shared" / "reference" / "social-stgcnn-official"
CHUNK = 128  # windows per networkx graph

pytestmark = [
    pytest.mark.data,
    pytest.mark.skipif(not (DATA / "eth_ucy").is_dir(), reason="real data not available"),
]


# ------------------------------------------------------------------ upstream, from the files


@cache
def raw_file(path: Path) -> tuple[np.ndarray, dict[tuple[float, float], np.ndarray]]:
    """Unique frames and ``(frame, id) -> rounded (x, y)`` float64, as upstream reads them."""
    with open(path) as f:
        rows = [[float(v) for v in line.split()] for line in f if line.strip()]
    data = np.around(np.asarray(rows, dtype=np.float64), decimals=4)
    lookup = {(r[0], r[1]): r[2:4] for r in data}
    return np.unique(data[:, 0]), lookup


def upstream_positions(w: Window) -> np.ndarray:
    """(20, V, 2) float64 positions of the window's agents, read from its raw file."""
    frames, lookup = raw_file(DATA / w.source)
    i = int(np.searchsorted(frames, w.start_frame))
    assert frames[i] == w.start_frame, f"{w.source}: no frame {w.start_frame}"
    assert list(w.agent_ids) == sorted(w.agent_ids)
    span = frames[i : i + SEQ_LEN]
    assert len(span) == SEQ_LEN
    # KeyError here means trajbench kept an agent that is missing in one of the frames
    return np.array([[lookup[(f, float(a))] for a in w.agent_ids] for f in span])


def upstream_rel(pos: np.ndarray) -> np.ndarray:
    """float64 subtraction, one cast to float32 (``obs_traj_rel ... .type(torch.float)``)."""
    rel = np.zeros_like(pos)
    rel[1:] = pos[1:] - pos[:-1]
    return rel.astype(np.float32)


def anorm_weights(x: np.ndarray) -> np.ndarray:
    """``anorm`` for every pair of x (..., V, 2) float32: float32 differences, squares and
    sum (upstream's 0-d tensor arithmetic), then float64 ``math.sqrt`` and ``1 / norm``."""
    d = x[..., :, None, :] - x[..., None, :, :]
    sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    assert sq.dtype == np.float32
    norm = np.sqrt(sq.astype(np.float64))
    with np.errstate(divide="ignore"):
        return np.where(norm == 0, 0.0, 1.0 / norm)


def anorm_literal(p1: torch.Tensor, p2: torch.Tensor) -> float:
    """Upstream's ``anorm`` on two float32 rows, as written there."""
    norm = math.sqrt((p1[0] - p2[0]) ** 2 + (p1[1] - p2[1]) ** 2)
    return 0 if norm == 0 else 1 / norm


def networkx_laplacians(weights: list[np.ndarray]) -> list[np.ndarray]:
    """networkx normalized Laplacian of each (T, V, V) weight stack, a_ii = 1.

    The frames of all windows are disjoint components of one graph, whose normalized
    Laplacian is block diagonal in them: one networkx call per chunk, not per frame.
    """
    g = nx.Graph()
    blocks, offset = [], 0
    for w in weights:
        t_len, v, _ = w.shape
        for t in range(t_len):
            nodes = range(offset, offset + v)
            g.add_nodes_from(nodes)
            hs, ks = np.nonzero(np.triu(w[t], 1))
            edges = zip(offset + hs, offset + ks, w[t, hs, ks], strict=True)
            g.add_weighted_edges_from((int(h), int(k), float(x)) for h, k, x in edges)
            g.add_weighted_edges_from((n, n, 1.0) for n in nodes)
            offset += v
        blocks.append((t_len, v))
    lap = nx.normalized_laplacian_matrix(g, nodelist=range(offset)).tocoo()
    node_win = np.concatenate([np.full(t * v, i) for i, (t, v) in enumerate(blocks)])
    node_t = np.concatenate([np.repeat(np.arange(t), v) for t, v in blocks])
    node_v = np.concatenate([np.tile(np.arange(v), t) for t, v in blocks])
    r, c = lap.row, lap.col
    assert np.all(node_win[r] == node_win[c]) and np.all(node_t[r] == node_t[c])
    out = [np.zeros((t, v, v)) for t, v in blocks]
    for i in np.unique(node_win[r]):
        sel = node_win[r] == i
        out[i][node_t[r[sel]], node_v[r[sel]], node_v[c[sel]]] = lap.data[sel]
    return out


# ------------------------------------------------------------------ the checks


@cache
def official(scene: str):
    model = create_model("social_stgcnn", weights=str(OFFICIAL / f"{scene}.pth"))
    ref = RefSocialSTGCNN().double()
    path = OFFICIAL / f"{scene}.pth"
    ref.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return model.eval(), ref.eval()


def check_split(scene: str, split: str, step: int = 1) -> None:
    """Every ``step``-th window of the split, checked one by one against upstream."""
    windows = load_split(DATA, scene, split)[::step]
    worst_lap = worst_out = 0.0
    models = official(scene) if OFFICIAL.is_dir() else None
    for start in range(0, len(windows), CHUNK):
        chunk = windows[start : start + CHUNK]
        rels = [upstream_rel(upstream_positions(w)) for w in chunk]
        laps = networkx_laplacians([anorm_weights(r) for r in rels])
        batch = collate(chunk)
        with torch.no_grad():
            raw = None
            if models is not None:
                raw = models[0](batch.obs_rel.permute(0, 3, 1, 2), batch.obs_laplacian, batch.mask)
            for i, (w, rel, lap) in enumerate(zip(chunk, rels, laps, strict=True)):
                where = f"{scene}/{split} {w.source} frame {w.start_frame:g}"
                n = w.num_agents
                assert torch.equal(batch.rel[i, :, :n], torch.from_numpy(rel)), where
                got = batch.laplacian[i, :, :n, :n].double().numpy()
                err = float(np.abs(got - lap).max())
                assert err <= 1e-5, f"{where}: Laplacian differs by {err:.3g}"
                off = ~np.eye(n, dtype=bool)
                assert np.array_equal((got == 0) & off, (lap == 0) & off), f"{where}: edges"
                worst_lap = max(worst_lap, err)
                if raw is None:
                    continue
                v = torch.from_numpy(rel[:OBS_LEN]).double().permute(2, 0, 1).unsqueeze(0)
                one = models[1](v, torch.from_numpy(lap[:OBS_LEN]))[0]
                err = float((raw[i, :, :, :n].double() - one).abs().max())
                assert err <= 1e-4, f"{where}: official {scene} output differs by {err:.3g}"
                worst_out = max(worst_out, err)
    print(f"{scene}/{split}: {len(windows)} windows, |dL| <= {worst_lap:.2g}, out {worst_out:.2g}")


def test_anorm_vectorised_equals_the_literal_one():
    """The reference's numpy anorm equals upstream's scalar one bit for bit."""
    for scene in SCENES:
        for w in load_split(DATA, scene, "test")[::60]:
            rel = upstream_rel(upstream_positions(w))
            weights = anorm_weights(rel)
            x = torch.from_numpy(rel)
            for t in range(1, SEQ_LEN):
                for h in range(w.num_agents):
                    for k in range(h + 1, w.num_agents):
                        assert weights[t, h, k] == anorm_literal(x[t, h], x[t, k])


@pytest.mark.parametrize("scene", SCENES)
def test_test_split_sample_equals_upstream(scene):
    """All of ETH's and HOTEL's test windows (the issue's cases), every 10th of the
    crowded scenes' (about 10 s in all); the full sweep below is ``slow``."""
    check_split(scene, "test", step=1 if scene in ("eth", "hotel") else 10)


@pytest.mark.slow
@pytest.mark.parametrize("split", ["train", "val", "test"])
@pytest.mark.parametrize("scene", SCENES)
def test_every_window_equals_upstream(scene, split):
    check_split(scene, split)
