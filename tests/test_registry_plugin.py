import sys
import textwrap

import pytest
import torch
from helpers import random_windows

from trajbench.models.registry import create_model, list_models, reset_registry_cache
from trajbench.protocols.evaluate import evaluate_windows


def test_unknown_model_suggests_close_names():
    with pytest.raises(KeyError, match="Did you mean .social_stgcnn."):
        create_model("social_stgcn")


def test_builtin_models_registered():
    names = list_models()
    for n in ("social_stgcnn", "constant_velocity", "constant_velocity_sampled"):
        assert n in names


@pytest.fixture
def plugin_dist(tmp_path, monkeypatch):
    """A real installed distribution: package + dist-info with an entry point."""
    pkg = tmp_path / "tinyplug"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        textwrap.dedent(
            """
            import torch
            from trajbench.models.base import ModelMeta, Prediction, to_absolute

            class Still:
                meta = ModelMeta(name="tiny_still", description="stands still")

                def predict(self, batch, *, num_samples, generator):
                    shape = (batch.batch_size, batch.pred_len, batch.max_agents, 2)
                    disp = torch.zeros(num_samples, *shape)
                    return Prediction(samples=to_absolute(disp, batch.last_obs))

            def make(weights=None):
                return Still()
            """
        )
    )
    info = tmp_path / "tinyplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tinyplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[trajbench.models]\ntiny_still = tinyplug:make\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reset_registry_cache()
    yield
    sys.modules.pop("tinyplug", None)
    monkeypatch.undo()
    reset_registry_cache()


def test_entry_point_plugin_is_found_and_evaluates(plugin_dist):
    assert "tiny_still" in list_models()
    model = create_model("tiny_still")
    windows = random_windows([2, 3, 4])
    ev = evaluate_windows(model, windows, metrics=["ade", "fde"], k=5)
    # standing still: the error at the last step is the distance travelled in 12 steps
    expect = torch.cat(
        [torch.linalg.vector_norm(w.fut[-1] - w.obs[-1], dim=-1) for w in windows]
    ).mean()
    assert ev.values["fde"] == pytest.approx(float(expect), rel=1e-5)
