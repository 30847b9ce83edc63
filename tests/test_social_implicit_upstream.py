"""Social-Implicit's official checkpoints against the authors' own test scripts.

``golden/social_implicit_upstream.json`` holds what ``test_ade_fde.py`` and
``test_amd_amv_kde.py`` of abduallahmohamed/Social-Implicit printed when run on this
project's CPU (see the file's ``how`` for the patches: ``.cuda()`` removed, the global
RNGs seeded, which upstream leaves unseeded). Two kinds of check:

- Exact: trajbench's model fed upstream's own noise stream (the global torch RNG after
  ``manual_seed(seed)``: one draw for the DataLoader iterator's base seed, then one
  (K, 2) ``MultivariateNormal`` sample per window in loader order) gives upstream's
  best-of-20 ADE/FDE to rounding. So model, data, window order and metric are upstream's.
- SDD's 31 test files are read in the order upstream's loader read them (``loader_order``
  in the golden file: ``os.listdir``'s order there), each file's windows in frame order.
- Spread: trajbench's own evaluation (each window's noise from its own stream) over
  several seeds agrees with upstream's runs within the seed-to-seed spread:
  |mean_trajbench - mean_upstream| <= 3 sqrt(s^2 / n_upstream + s^2 / n_trajbench), s the
  per-seed standard deviation of trajbench's values.
"""

from __future__ import annotations

import json
import math
import os
import statistics
from pathlib import Path

import pytest
import torch

from trajbench.bench.weights import official_options
from trajbench.datasets.batch import collate
from trajbench.models.registry import create_model
from trajbench.protocols.evaluate import evaluate_windows

ROOT = Path(__file__).resolve().parent
DATA = Path(os.environ.get("TRAJBENCH_DATA", ROOT.parents[1] / "shared" / "data"))
OFFICIAL = DATA.resolve().parent / "reference" / "social-implicit-official"
UPSTREAM = json.loads((ROOT / "golden" / "social_implicit_upstream.json").read_text())
pytestmark = [
    pytest.mark.data,
    pytest.mark.skipif(
        not (OFFICIAL / "eth.pth").is_file() or not (DATA / "eth_ucy").is_dir(),
        reason="official Social-Implicit checkpoints or real data not available",
    ),
]


def _model(scene: str):
    opts = official_options("social_implicit", scene)
    return create_model("social_implicit", weights=str(OFFICIAL / f"{scene}.pth"), **opts)


SDD = pytest.mark.skipif(
    not (OFFICIAL / "sdd.pth").is_file() or not (DATA / "sdd").is_dir(),
    reason="official Social-Implicit SDD checkpoint or SDD data not available",
)


def _scene(name: str):
    return pytest.param(name, marks=SDD) if name == "sdd" else name


def _windows(scene: str):
    """The test windows in upstream's loader order: its files as it listed them (a
    single-file scene: that file), each file's windows by start frame."""
    from trajbench.datasets.scenes import load_split

    windows = load_split(DATA, scene, "test")
    order = UPSTREAM.get("loader_order", {}).get(scene)
    if order is None:
        return windows
    rank = {name: i for i, name in enumerate(order)}
    return sorted(windows, key=lambda w: (rank[Path(w.source).name], w.start_frame))


def upstream_stream_samples(scene: str, seed: int, k: int, every: int = 1):
    """(window, samples (K, 12, V, 2)) for each window upstream's run covered (every
    ``every``-th, in upstream's loader order), from upstream's noise stream: the global
    torch RNG after ``manual_seed(seed)``, one draw for the DataLoader iterator's base
    seed, then one (K, 2) sample per covered window."""
    model, windows = _model(scene), _windows(scene)[::every]
    torch.manual_seed(seed)
    normal = torch.distributions.MultivariateNormal(torch.zeros(2), torch.eye(2))
    torch.empty((), dtype=torch.int64).random_()  # the DataLoader iterator's base seed
    for w in windows:
        eps = normal.sample((k,)).double()[:, None]  # (K, 1, 2): drawn in float32, cast
        batch = collate([w], dtype=torch.float64).observed()
        with torch.no_grad():
            disp = model(batch.obs_rel, batch.mask, eps)
        yield w, (disp.cumsum(2) + batch.last_obs[None, :, None])[:, 0]


def upstream_stream_ade_fde(scene: str, seed: int, k: int = 20) -> tuple[float, float]:
    """Best-of-k ADE/FDE with upstream's noise stream (module docstring)."""
    ade, fde = [], []
    for w, samples in upstream_stream_samples(scene, seed, k):
        err = (samples - w.positions64[w.obs_len :]).norm(dim=-1)  # (K, 12, V)
        ade += err.mean(1).min(0).values.tolist()
        fde += err[:, -1].min(0).values.tolist()
    return sum(ade) / len(ade), sum(fde) / len(fde)


@pytest.mark.parametrize("scene", ["eth", "hotel", "zara1", "zara2", _scene("sdd")])
def test_upstream_noise_stream_gives_upstream_ade_fde_exactly(scene):
    for run in UPSTREAM["ade_fde"][scene][:2]:
        ade, fde = upstream_stream_ade_fde(scene, run["seed"])
        assert ade == pytest.approx(run["ade"], rel=1e-12)
        assert fde == pytest.approx(run["fde"], rel=1e-12)


def within_spread(ours: list[float], theirs: list[float]) -> tuple[bool, str]:
    s = statistics.stdev(ours)
    bound = 3 * math.sqrt(s * s / len(theirs) + s * s / len(ours))
    diff = statistics.mean(ours) - statistics.mean(theirs)
    return abs(diff) <= bound, f"difference {diff:+.4f}, bound {bound:.4f}"


def _ade_fde_spread(scene: str, seeds: int = 10) -> None:
    model, windows = _model(scene), _windows(scene)
    runs = [
        evaluate_windows(model, windows, metrics=["ade", "fde"], k=20, seed=s) for s in range(seeds)
    ]
    for metric in ("ade", "fde"):
        ours = [r.values[metric] for r in runs]
        theirs = [r[metric] for r in UPSTREAM["ade_fde"][scene]]
        ok, why = within_spread(ours, theirs)
        assert ok, f"{scene} {metric}: {why}"


@pytest.mark.parametrize("scene", ["eth", "hotel"])
def test_ade_fde_within_upstream_spread(scene):
    # small scenes: their seed-to-seed spread is wide (ETH: 181 agents) and each seed
    # costs a fraction of a second, so 40 seeds pin trajbench's mean and spread down
    _ade_fde_spread(scene, seeds=40)


@pytest.mark.slow
@pytest.mark.parametrize(
    "scene", [_scene(s) for s in sorted(set(UPSTREAM["ade_fde"]) - {"eth", "hotel"})]
)
def test_ade_fde_within_upstream_spread_large_scenes(scene):
    _ade_fde_spread(scene)


def per_window_kde(stats) -> float:
    """KDE-NLL averaged as upstream does: per window over (agent, step), then windows."""
    n = int(stats.window.max()) + 1
    ones = torch.ones(len(stats.window), dtype=torch.float64)
    total = torch.zeros(n, dtype=torch.float64).index_add_(0, stats.window, stats.rows[:, 0])
    count = torch.zeros(n, dtype=torch.float64).index_add_(0, stats.window, ones)
    return float((total[count > 0] / count[count > 0]).mean())


@pytest.mark.slow
@pytest.mark.parametrize("scene", [_scene(s) for s in sorted(UPSTREAM["amd_amv_kde"])])
def test_amd_amv_kde_at_1000_samples_within_upstream_spread(scene):
    model, windows = _model(scene), _windows(scene)
    every = UPSTREAM["amd_amv_kde"][scene][0]["every"]
    windows = windows[::every]  # the windows upstream's run covered
    metrics = ["amd", "amv", "kde_nll"]
    runs = [evaluate_windows(model, windows, metrics=metrics, k=20, seed=s) for s in range(20)]
    ours = {
        "amd": [r.values["amd"] for r in runs],
        "amv": [r.values["amv"] for r in runs],
        "kde": [per_window_kde(r.stats["kde_nll"]) for r in runs],
    }
    for metric, values in ours.items():
        theirs = [r[metric] for r in UPSTREAM["amd_amv_kde"][scene]]
        ok, why = within_spread(values, theirs)
        assert ok, f"{scene} {metric}: {why}"


def upstream_stream_amd_amv_kde(scene: str, seed: int, every: int, k: int = 1000):
    """AMD, AMV and KDE-NLL of upstream's K = 1000 run (:func:`upstream_stream_samples`),
    scored by trajbench's own building blocks: the GMM
    search and distance of ``protocols.amd``, ``kde_logpdf`` without its 1 cm floor and
    with upstream's clip at -20, each averaged over the window's (step, agent), then
    over windows, as upstream does."""
    from trajbench.protocols.amd import fit_best_gmm, gmm_mahalanobis
    from trajbench.protocols.draws import max_eigenvalue_2x2
    from trajbench.protocols.kde import kde_logpdf

    amd, amv, kde = [], [], []
    for w, samples in upstream_stream_samples(scene, seed, k, every):
        x = samples.reshape(k, -1, 2).permute(0, 2, 1)  # (K, 2, 12 V): one group per (step, agent)
        truth = w.positions64[w.obs_len :].reshape(-1, 2)
        gmm = fit_best_gmm(x)
        amd.append(float(gmm_mahalanobis(gmm, truth).mean()))
        amv.append(float(max_eigenvalue_2x2(gmm.moments()[1].mean(0)[None])[0]))
        logp, _ = kde_logpdf(x, truth.T[None], min_var=0.0)
        kde.append(float(-logp.clamp_min(-20).mean()))
    return [sum(v) / len(v) for v in (amd, amv, kde)]


@pytest.mark.slow
@pytest.mark.parametrize("scene", [_scene(s) for s in sorted(UPSTREAM["amd_amv_kde"])])
def test_upstream_noise_stream_gives_upstream_amd_amv_kde_exactly(scene):
    # with upstream's samples the two codes agree: both scenes' mixtures are unimodal
    # enough that the k-means start (random upstream, deterministic here) plays no part
    for run in UPSTREAM["amd_amv_kde"][scene]:
        amd, amv, kde = upstream_stream_amd_amv_kde(scene, run["seed"], run["every"])
        assert amd == pytest.approx(run["amd"], rel=1e-9)
        assert amv == pytest.approx(run["amv"], rel=1e-9)
        assert kde == pytest.approx(run["kde"], rel=1e-9)
