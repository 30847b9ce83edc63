from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import random_windows
from upstream_reference import RefSocialSTGCNN, ref_graph

from trajbench.datasets.batch import collate
from trajbench.models.registry import create_model

OFFICIAL = Path(__file__).resolve().parents[2] / "shared/reference/social-stgcnn-official"


def _random_state(seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    model = create_model("social_stgcnn")
    sd = model.state_dict()
    for k, v in sd.items():
        if v.dtype.is_floating_point:
            sd[k] = torch.randn_like(v) * 0.3 + (1.0 if "running_var" in k else 0.0)
            if "running_var" in k:
                sd[k] = sd[k].abs() + 0.1
    return sd


def test_state_dict_matches_upstream_layout():
    keys = set(create_model("social_stgcnn").state_dict())
    assert "st_gcns.0.tcn.2.weight" in keys and "tpcnn_ouput.weight" in keys
    assert "tpcnns.4.weight" in keys and "prelus.4.weight" in keys
    n = sum(p.numel() for p in create_model("social_stgcnn").parameters())
    assert n == 7563


@pytest.mark.skipif(not OFFICIAL.is_dir(), reason="official checkpoints not present")
def test_official_checkpoints_load_strictly():
    for scene in ("eth", "hotel", "univ", "zara1", "zara2"):
        create_model("social_stgcnn", weights=str(OFFICIAL / f"{scene}.pth"))


def _states():
    states = [_random_state()]
    if OFFICIAL.is_dir():
        states.append(torch.load(OFFICIAL / "eth.pth", map_location="cpu", weights_only=True))
    return states


@pytest.mark.parametrize("sd", _states(), ids=lambda sd: "state")
def test_port_equals_independent_reference_one_by_one_and_padded(sd):
    port = create_model("social_stgcnn")
    port.load_state_dict(sd)
    ref = RefSocialSTGCNN()
    ref.load_state_dict(sd)
    ref.eval()
    windows = random_windows([1, 3, 7, 2, 5])
    batch = collate(windows)
    with torch.no_grad():
        padded = port(batch.obs_rel.permute(0, 3, 1, 2), batch.obs_laplacian, batch.mask)
        for i, w in enumerate(windows):
            rel = w.rel[:8]
            lap = torch.tensor(ref_graph(rel.double().numpy()), dtype=torch.float32)
            one = ref(rel.permute(2, 0, 1).unsqueeze(0), lap)[0]
            n = w.num_agents
            # float32 round-off scales with the output size (random weights give ~100)
            tol = 1e-5 * max(1.0, float(one.detach().abs().max()))
            np.testing.assert_allclose(padded[i, :, :, :n], one, atol=tol)
            assert torch.all(padded[i, :, :, n:] == 0)


def test_predict_is_seeded_and_absolute():
    model = create_model("social_stgcnn")
    model.load_state_dict(_random_state(1))
    batch = collate(random_windows([2, 4]))
    with torch.no_grad():
        a = model.predict(batch, num_samples=20, noise=torch.Generator().manual_seed(3))
        b = model.predict(batch, num_samples=20, noise=torch.Generator().manual_seed(3))
        many = model.predict(batch, num_samples=4000, noise=torch.Generator().manual_seed(4))
    assert a.samples.shape == (20, 2, 12, 4, 2)
    assert torch.equal(a.samples, b.samples)
    assert a.gaussian.mu.shape == (1, 2, 12, 4, 2)
    # the first predicted point is the last observed one plus a draw around mu
    g = many.gaussian
    mean_first = many.samples[:, :, 0].mean(0)
    expect = batch.last_obs + g.mu[0, :, 0]
    tol = 5 * g.sigma[0, :, 0] / 4000**0.5
    assert torch.all(((mean_first - expect).abs() <= tol)[batch.mask])


def test_training_batchnorm_uses_per_window_statistics():
    """Train-mode forward of a padded batch equals one-window-per-forward (upstream)."""
    sd = _random_state(2)
    port = create_model("social_stgcnn")
    port.load_state_dict(sd)
    port.train()
    ref = RefSocialSTGCNN()
    ref.load_state_dict(sd)
    ref.train()
    windows = random_windows([3, 6, 2])
    batch = collate(windows)
    padded = port(batch.obs_rel.permute(0, 3, 1, 2), batch.obs_laplacian, batch.mask)
    for i, w in enumerate(windows):
        rel = w.rel[:8]
        lap = torch.tensor(ref_graph(rel.double().numpy()), dtype=torch.float32)
        one = ref(rel.permute(2, 0, 1).unsqueeze(0), lap)[0]
        n = w.num_agents
        tol = 1e-5 * max(1.0, float(one.detach().abs().max()))
        np.testing.assert_allclose(padded[i, :, :, :n].detach(), one.detach(), atol=tol)
    # running statistics after three sequential windows equal the closed-form update
    for key in ("st_gcns.0.tcn.0.running_mean", "st_gcns.0.residual.1.running_var"):
        np.testing.assert_allclose(port.state_dict()[key], ref.state_dict()[key], atol=1e-5)
