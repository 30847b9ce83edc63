"""Predictors see only the past, and what they return is checked (issue 14.3)."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import random_windows

from trajbench.datasets.batch import FutureAccessError, ObsBatch, collate
from trajbench.models.base import (
    BivariateGaussian,
    ModelMeta,
    Prediction,
    sample_displacements,
    to_absolute,
)
from trajbench.models.registry import create_model
from trajbench.protocols.contract import NonFinitePredictionError, PredictionContractError
from trajbench.protocols.evaluate import evaluate_windows


class _Plugin:
    """Constant velocity with a hook to break its output."""

    def __init__(self, name: str):
        self.meta = ModelMeta(name=name, description="test")
        self.inner = create_model("constant_velocity")

    def predict(self, batch, *, num_samples, noise):
        return self.inner.predict(batch, num_samples=num_samples, noise=noise)


class ReadsFuture(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        return Prediction(batch.fut[None].expand(num_samples, -1, -1, -1, -1).clone())


class PeeksStorage(_Plugin):
    """Tries the storage behind the observed positions: it holds the past only."""

    def predict(self, batch, *, num_samples, noise):
        store = batch.positions.untyped_storage()
        assert store.nbytes() == batch.positions.numel() * batch.positions.element_size()
        return super().predict(batch, num_samples=num_samples, noise=noise)


class WrongShape(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        return Prediction(
            super().predict(batch, num_samples=num_samples, noise=noise).samples[:, :, :11]
        )


class Swapped(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        s = super().predict(batch, num_samples=num_samples, noise=noise).samples
        return Prediction(s.transpose(0, 1).contiguous())


class NoComponentAxis(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        pred = super().predict(batch, num_samples=num_samples, noise=noise)
        b, v = batch.mask.shape
        shape = (b, batch.pred_len, v)
        g = BivariateGaussian(torch.zeros(*shape, 2), torch.ones(*shape, 2), torch.zeros(shape))
        return Prediction(pred.samples, g)


class NaNOnReal(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        s = super().predict(batch, num_samples=num_samples, noise=noise).samples.clone()
        s[3, 0, 5, 0, 1] = float("nan")
        return Prediction(s)


class FarOnReal(_Plugin):
    """Finite but beyond the data's ±1e6 m: a square of it overflows float32."""

    def predict(self, batch, *, num_samples, noise):
        s = super().predict(batch, num_samples=num_samples, noise=noise).samples.clone()
        s[3, 0, 5, 0, 1] = 3e19
        return Prediction(s)


class FarInFreshDraws(_Plugin):
    """Sane at the evaluation's K, diverging only in a metric's larger fresh draw."""

    def predict(self, batch, *, num_samples, noise):
        s = super().predict(batch, num_samples=num_samples, noise=noise).samples.clone()
        if num_samples > 20:
            s[-1, -1, 5, 0, 1] = 3e19
        return Prediction(s)


class WrongDtype(_Plugin):
    def predict(self, batch, *, num_samples, noise):
        return Prediction(
            super().predict(batch, num_samples=num_samples, noise=noise).samples.double()
        )


WINDOWS = random_windows([2, 3, 3], seed=4)


def _eval(model, metrics=("ade",)):
    return evaluate_windows(model, WINDOWS, metrics=list(metrics))


def test_reading_the_future_is_an_error_naming_the_model():
    with pytest.raises(PredictionContractError, match=r"oracle\.predict: .*fut is the future"):
        _eval(ReadsFuture("oracle"))


def test_the_observed_batch_holds_no_future_frames():
    batch = collate(WINDOWS)
    obs = batch.observed()
    assert isinstance(obs, ObsBatch) and obs.positions.shape[1] == batch.obs_len
    assert obs.pred_len == batch.pred_len and obs.laplacian.shape[1] == batch.obs_len
    assert torch.equal(obs.last_obs, batch.last_obs) and torch.equal(obs.obs_rel, batch.obs_rel)
    for name in ("fut", "fut_rel"):
        with pytest.raises(FutureAccessError):
            getattr(obs, name)
    _eval(PeeksStorage("peek"))  # copies, not views of the 20-frame tensors


@pytest.mark.parametrize(
    ("model", "pattern"),
    [
        (
            WrongShape("short"),
            r"short\.predict returned samples of shape \(20, 1, 11, 2, 2\), "
            r"expected \(S, B, T_pred, V, 2\) = \(20, 1, 12, 2, 2\)",
        ),
        (
            Swapped("swap"),
            r"swap\.predict returned samples of shape \(1, 20, 12, 2, 2\).*"
            r"\(20, 1, 12, 2, 2\) \(samples and windows swapped\?\)",
        ),
        (
            NoComponentAxis("flat"),
            r"flat\.predict returned gaussian\.mu of shape \(1, 12, 2, 2\), "
            r"expected \(M, B, T_pred, V, 2\)",
        ),
        (
            WrongDtype("f64"),
            r"f64\.predict returned samples of dtype torch\.float64, expected "
            r"the batch's torch\.float32",
        ),
    ],
)
def test_a_prediction_breaking_the_contract_is_a_clear_error(model, pattern):
    with pytest.raises(PredictionContractError, match=pattern):
        _eval(model)


def test_nan_on_a_real_agent_names_the_window():
    with pytest.raises(NonFinitePredictionError, match=r"nan\b.*synthetic4 frame 0"):
        _eval(NaNOnReal("nan"))
    assert issubclass(NonFinitePredictionError, PredictionContractError)
    assert issubclass(PredictionContractError, ValueError)  # the CLI prints one line


def test_a_finite_position_beyond_the_data_bound_names_the_window():
    # what a diverging CVAE gave on PAMELA: finite samples whose squared error is inf
    assert not torch.isfinite(torch.tensor(3e19) ** 2)
    with pytest.raises(NonFinitePredictionError, match=r"beyond ±1e\+06 m.*synthetic4 frame 0"):
        _eval(FarOnReal("far"), metrics=("ade", "fde", "ade_joint"))


def test_a_divergence_in_a_metrics_fresh_draw_names_the_file_and_frame():
    # kde_nll draws its own 1000 samples from the model; the error once said only
    # "window 38 of the batch" there (spread-matched SPP refit, HOTEL)
    with pytest.raises(NonFinitePredictionError, match=r"synthetic\d+ frame \d+ \(1 agents\)"):
        _eval(FarInFreshDraws("fresh"), metrics=("ade", "kde_nll"))
    _eval(FarInFreshDraws("fresh"), metrics=("ade",))  # K = 20 alone is sane


def test_contract_errors_reach_the_user_as_one_line(capsys, monkeypatch):
    from trajbench.cli import cli, eval_cmd

    def fail(args):
        _eval(Swapped("swap"))

    monkeypatch.setattr(eval_cmd, "run", fail)
    assert cli.main(["eval", "--model", "constant_velocity", "--scenes", "eth"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "swap.predict returned samples" in err
    assert "Traceback" not in err


def test_the_extra_draws_are_checked_too():
    class ShortExtra(_Plugin):
        def predict(self, batch, *, num_samples, noise):
            s = super().predict(batch, num_samples=num_samples, noise=noise).samples
            return Prediction(s[: min(num_samples, 20)])

    with pytest.raises(PredictionContractError, match=r"\(20, 1, 12, 2, 2\).*\(200, 1, 12, 2, 2\)"):
        evaluate_windows(
            ShortExtra("short"), WINDOWS, metrics=["kde_nll"], options={"kde_samples": 200}
        )


def test_builtin_models_meet_the_contract():
    for name in ("constant_velocity", "constant_velocity_sampled", "social_stgcnn"):
        torch.manual_seed(0)
        ev = _eval(create_model(name), metrics=("ade", "nll"))
        assert ev.values["ade"] is not None

    # a plugin written for the old ``generator`` argument still runs
    class Old:
        meta = ModelMeta(name="old", description="test")

        def predict(self, batch, *, num_samples, generator):
            b, v = batch.mask.shape
            disp = 0.1 * torch.randn(num_samples, b, batch.pred_len, v, 2, generator=generator)
            return Prediction(to_absolute(disp, batch.last_obs))

    a, b = _eval(Old()), evaluate_windows(Old(), WINDOWS[::-1], metrics=["ade"], batch_size=1)
    assert a.values == b.values


def test_builtin_predict_still_takes_the_old_generator_keyword():
    obs = collate(WINDOWS).observed()
    model = create_model("constant_velocity_sampled")
    a = model.predict(obs, num_samples=3, generator=torch.Generator().manual_seed(1))
    b = model.predict(obs, num_samples=3, noise=torch.Generator().manual_seed(1))
    assert torch.equal(a.samples, b.samples)
    with pytest.raises(TypeError, match="noise="):
        model.predict(obs, num_samples=3)


class BadGaussian(_Plugin):
    """A Gaussian of the right shape whose values no density has (issue 27)."""

    def __init__(self, name, field, value):
        super().__init__(name)
        self.meta = ModelMeta(name=name, description="test", has_gaussian=True)
        self.field, self.value = field, value

    def predict(self, batch, *, num_samples, noise):
        pred = super().predict(batch, num_samples=num_samples, noise=noise)
        b, v = batch.mask.shape
        shape = (1, b, batch.pred_len, v)
        g = {"mu": torch.zeros(*shape, 2), "sigma": torch.ones(*shape, 2)}
        g["rho"] = torch.zeros(shape)
        g[self.field][0, 0, 3, 0] = self.value
        return Prediction(pred.samples, BivariateGaussian(g["mu"], g["sigma"], g["rho"]))


@pytest.mark.parametrize(
    "field, value",
    [("sigma", -0.5), ("sigma", 0.0), ("sigma", float("inf")), ("sigma", float("nan")),
     ("rho", 1.0), ("rho", -1.5), ("rho", float("nan")), ("mu", float("nan")),
     ("mu", float("inf"))],
)  # fmt: skip
def test_a_gaussian_is_checked_for_its_values_too(field, value):
    with pytest.raises(PredictionContractError, match=rf"bad\.predict returned gaussian\.{field}"):
        _eval(BadGaussian("bad", field, value), metrics=("nll",))


def test_a_saturated_rho_is_refused_only_where_a_density_is_read():
    # a float32 tanh reaches exactly 1: the step's samples are defined (on a line), its
    # density is not; ADE/FDE (the robot set's metrics) score samples, NLL and ECE a density
    model = BadGaussian("bad", "rho", 1.0)
    assert torch.tanh(torch.tensor(9.02)) == 1.0  # where the CVAE's rho came from
    samples_only = _eval(model, metrics=("ade", "fde")).values
    assert math.isfinite(samples_only["ade"]) and math.isfinite(samples_only["fde"])
    for metric in ("nll", "ece"):
        with pytest.raises(PredictionContractError, match="rho that is not strictly between"):
            _eval(model, metrics=("ade", metric))
    with pytest.raises(PredictionContractError, match="rho that is not between -1 and 1"):
        _eval(BadGaussian("bad", "rho", -1.5), metrics=("ade", "fde"))
    g = model.predict(collate(WINDOWS).observed(), num_samples=1, noise=torch.Generator()).gaussian
    disp = sample_displacements(g, 4, torch.Generator().manual_seed(0), collate(WINDOWS).mask)
    assert torch.isfinite(disp).all()  # the degenerate Gaussian's draws
