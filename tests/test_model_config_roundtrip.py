"""A trained run's checkpoint records its model's ``config`` (meta.json ``model_config``)
and the paper's planner builds the model back from it as keyword arguments
(``paper.runs.checkpoint_model_kwargs``). So every registered model's config must be a
valid set of its own factory's arguments that rebuilds the same model: the KL-balanced
CVAE's config once carried a flag its constructor refused, and every evaluation of its
trained runs failed. (Models without a ``config``, e.g. Social-STGCNN, are rebuilt from
their run's ``model_kwargs`` instead.)"""

from __future__ import annotations

import torch

from trajbench.models.registry import create_model, list_models


def test_every_models_config_rebuilds_it() -> None:
    checked = []
    for name in list_models():
        model = create_model(name)
        config = getattr(model, "config", None)
        if not isinstance(config, dict) or not isinstance(model, torch.nn.Module):
            continue
        again = create_model(name, **config)
        assert again.config == config, name
        shapes = {k: v.shape for k, v in model.state_dict().items()}
        assert {k: v.shape for k, v in again.state_dict().items()} == shapes, name
        checked.append(name)
    variants = {"cvae_stgcnn_klbal.z20", "spp_cvae.kl_agent", "spp_cvae.bounded_logvar",
                "cvae_stgcnn.z20.refit_prior", "cvae_stgcnn.z20", "spp_cvae"}  # fmt: skip
    assert variants <= set(checked)
