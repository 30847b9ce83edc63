"""The vectorised graph equals upstream's loop + networkx, and the closed forms by hand."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import torch

from trajbench.datasets.batch import collate
from trajbench.datasets.graph import build_laplacian
from trajbench.datasets.window import Window
from trajbench.datasets.windows import windows_from_array


def anorm(p1, p2) -> float:
    """Upstream utils.anorm: 1/||p1 - p2||, 0 where the norm is 0."""
    norm = math.sqrt((p1[0] - p2[0]) ** 2 + (p1[1] - p2[1]) ** 2)
    return 0 if norm == 0 else 1 / norm


def upstream_laplacian(x: np.ndarray) -> np.ndarray:
    """Upstream seq_to_graph for one frame: loop adjacency with a_ii = 1, then networkx."""
    v = len(x)
    a = np.zeros((v, v))
    for h in range(v):
        a[h, h] = 1
        for k in range(h + 1, v):
            a[h, k] = a[k, h] = anorm(x[h], x[k])
    return nx.normalized_laplacian_matrix(nx.from_numpy_array(a)).toarray()


def lap(x, kernel="displacement", mask=None) -> np.ndarray:
    t = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    return build_laplacian(t, t, mask, kernel).numpy()


def test_two_agents_closed_form():
    # distance r between the agents: a_12 = 1/r, d = 1 + 1/r, L = [[1, -1], [-1, 1]] / (1 + r)
    for r in (0.5, 2.0, 3.0):
        x = [[[0.0, 0.0], [0.0, r]]]
        expected = np.array([[1.0, -1.0], [-1.0, 1.0]]) / (1.0 + r)
        np.testing.assert_allclose(lap(x)[0], expected, atol=1e-7)


def test_three_agents_by_hand():
    # 3-4-5 triangle: a_12 = 1/3, a_13 = 1/4, a_23 = 1/5
    x = [[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]]
    a = np.array([[1, 1 / 3, 1 / 4], [1 / 3, 1, 1 / 5], [1 / 4, 1 / 5, 1]])
    d = a.sum(1)
    expected = np.eye(3) - a / np.sqrt(np.outer(d, d))
    np.testing.assert_allclose(lap(x)[0], expected, atol=1e-7)
    np.testing.assert_allclose(lap(x)[0], upstream_laplacian(np.array(x[0])), atol=1e-7)


def test_coincident_agents_have_no_edge():
    x = np.array([[[1.0, 1.0], [1.0, 1.0], [2.0, 1.0]]])
    got = lap(x)[0]
    np.testing.assert_allclose(got, upstream_laplacian(x[0]), atol=1e-7)
    assert got[0, 1] == 0 and got[0, 0] == pytest.approx(0.5)


def test_all_zero_frame_gives_zero_laplacian():
    assert np.all(lap(np.zeros((1, 4, 2))) == 0)


@pytest.mark.parametrize("seed", range(6))
def test_random_frames_match_networkx(seed):
    rng = np.random.default_rng(seed)
    v = int(rng.integers(1, 9))
    x = rng.normal(size=(5, v, 2)).round(int(rng.integers(0, 3)))  # rounding makes ties
    x[1, : v // 2] = x[1, 0]  # coincident agents in frame 1
    got = lap(x)
    for t in range(len(x)):
        np.testing.assert_allclose(got[t], upstream_laplacian(x[t]), atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_padding_leaves_real_block_unchanged(seed):
    rng = np.random.default_rng(10 + seed)
    real, pad = 3 + seed, 2
    x = np.zeros((4, real + pad, 2))
    x[:, :real] = rng.normal(size=(4, real, 2))
    x[:, real:] = rng.normal(size=(4, pad, 2))  # garbage in padded slots must not leak
    mask = torch.tensor([True] * real + [False] * pad)
    got = lap(x, mask=mask)
    for t in range(4):
        np.testing.assert_allclose(got[t, :real, :real], upstream_laplacian(x[t, :real]), atol=1e-6)
    assert np.all(got[:, real:, :] == 0) and np.all(got[:, :, real:] == 0)


def window(rng, v: int) -> Window:
    steps = rng.normal(scale=0.3, size=(20, v, 2)).astype(np.float32)
    return Window(torch.from_numpy(steps.cumsum(0)), tuple(range(v)))


def test_batch_graph_uses_displacements_and_first_frame_is_zero():
    rng = np.random.default_rng(0)
    ws = [window(rng, 3), window(rng, 5)]
    batch = collate(ws)
    assert torch.all(batch.laplacian[:, 0] == 0)
    for b, w in enumerate(ws):
        rel = w.rel.numpy()
        n = w.num_agents
        for t in range(1, 20):
            np.testing.assert_allclose(
                batch.laplacian[b, t, :n, :n].numpy(), upstream_laplacian(rel[t]), atol=1e-5
            )
    assert torch.all(batch.laplacian[0, :, 3:, :] == 0)


def test_position_kernel_option():
    rng = np.random.default_rng(1)
    w = window(rng, 4)
    batch = collate([w], kernel="position")
    pos = w.positions.numpy()
    for t in range(20):
        np.testing.assert_allclose(
            batch.laplacian[0, t].numpy(), upstream_laplacian(pos[t]), atol=1e-5
        )
    assert not torch.all(batch.laplacian[0, 0] == 0)
    with pytest.raises(ValueError, match="needs positions"):
        build_laplacian(torch.zeros(1, 2, 2), None, kernel="position")
    with pytest.raises(ValueError, match="unknown kernel"):
        build_laplacian(torch.zeros(1, 2, 2), kernel="velocity")


def _side_by_side_rows() -> np.ndarray:
    """Two agents whose decimal steps are equal (0.1 m in x) at positions whose float32
    roundings differ: float64 displacements cast to float32 are equal, float32 ones not."""
    rows = []
    for f in range(20):
        rows += [[10.0 * f, 1.0, round(1.1 + 0.1 * f, 4), 0.5], [10.0 * f, 2.0, 7.3 + 0.1 * f, 0.5]]
    return np.array(rows)


def test_agents_moving_together_get_upstreams_graph():
    w = windows_from_array(_side_by_side_rows(), source="toy")[0]
    pos64 = np.round(_side_by_side_rows()[:, 2:], 4).reshape(20, 2, 2)
    rel32 = np.zeros_like(pos64)
    rel32[1:] = pos64[1:] - pos64[:-1]
    rel32 = rel32.astype(np.float32)  # upstream: float64 subtraction, then one cast
    from_f32 = w.positions[1:] - w.positions[:-1]
    assert not torch.equal(from_f32[:, 0], from_f32[:, 1])  # the old pipeline's edge
    assert np.array_equal(rel32[:, 0], rel32[:, 1])  # upstream: no edge
    batch = collate([w])
    assert np.array_equal(batch.rel[0].numpy(), rel32) and torch.equal(w.rel, batch.rel[0])
    for t in range(20):
        np.testing.assert_array_equal(batch.laplacian[0, t].numpy(), upstream_laplacian(rel32[t]))
    assert torch.all(batch.laplacian[0, :, 0, 1] == 0)


def test_window_displacements_default_and_checks():
    pos = torch.tensor(np.random.default_rng(3).normal(size=(20, 3, 2)), dtype=torch.float32)
    w = Window(pos, (0, 1, 2))
    assert torch.equal(w.rel[1:], pos[1:] - pos[:-1]) and torch.all(w.rel[0] == 0)
    with pytest.raises(ValueError, match="displacements must be float32"):
        Window(pos, (0, 1, 2), displacements=torch.zeros(20, 2, 2))
