"""The ego's control forecast fitted after the world model, on windows encoded once (``pfp-rl fit-forecast``; ours).

Trained from the first step beside the world model (``decoder.odometry_controls="predicted"`` in ``pfp-rl train``),
the forecast gained 5 points at the junctions and lost the racetrack (docs/LEARNING.md, "The ego's own future").
Here it is fitted afterwards, the world model frozen: :func:`encode_windows` runs perception and dynamics once
per training window and keeps z_t, the command, the controls applied over the last frame and the expert's
controls of the N_f frames to come; :func:`fit_ego_forecast` then fits each member of the
:class:`~pfp_rl.models.ego_motion.EgoControlEnsemble` on its own bootstrap of those windows (AdamW, weight decay,
Gaussian noise on z_t) and the ensemble's :class:`~pfp_rl.models.familiarity.FamiliarityGate` on all of them.
:func:`with_forecast` turns a model that reads the last controls into one that reads the forecast, its other
weights unchanged: before fitting, the two predict exactly the same futures.

Shapes (:func:`encode_windows`):
    ``"dynamics"`` [N, C_d, h, w], ``"command"`` [N], ``"speed"``, ``"steering"`` [N, 1] (applied over the last
    frame), ``"future_speed"``, ``"future_steering"`` [N, N_f, 1] (frames t .. t + N_f - 1)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.data.sources import Paths, iter_fixed_batches
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.objectives.terms import ego_control_loss

__all__ = ["ForecastFitResult", "check_forecastable", "encode_windows", "fit_ego_forecast", "forecast_loss",
           "with_forecast"]


@dataclass
class ForecastFitResult:
    """What :func:`fit_ego_forecast` did: per member, the loss on its windows (control units, mean of the first and
    the last tenth of the steps); the last controls' loss on all windows; the gate's two distance thresholds."""

    steps: int
    windows: int
    last_controls_loss: float
    member_loss_start: list[float] = field(default_factory=list)
    member_loss_end: list[float] = field(default_factory=list)
    gate: dict[str, float] = field(default_factory=dict)


def check_forecastable(config: PFPConfig) -> None:
    """Raise a ValueError unless the odometry of ``config``'s model reads the last applied controls or a forecast of
    them (checked before training or encoding)."""
    decoder = config.decoder
    if not decoder.odometry or decoder.odometry_controls == "next":
        raise ValueError(f"A forecast replaces the last applied controls the odometry reads; this model has "
                         f"decoder.odometry={decoder.odometry}, odometry_controls={decoder.odometry_controls!r}. Use a "
                         f"model trained with odometry_controls='last' (the cpu preset) or 'predicted'.")


def with_forecast(model: PFPModel, *, members: int = 1, top_speed: float | None = None) -> PFPModel:
    """A copy of ``model`` whose odometry reads an unfitted forecast of ``members`` predictors
    (``decoder.odometry_controls="predicted"``, ``decoder.forecast_top_speed=top_speed``), every other part's weights
    (and freezing) as in ``model``. Unfitted, the forecast is the last applied controls: the copy predicts what
    ``model`` predicts when it reads those (``"last"``)."""
    check_forecastable(model.config)
    config = model.config.replace(decoder={"odometry_controls": "predicted", "forecast_members": members,
                                           "forecast_top_speed": top_speed})
    return model.rebuilt(config, fresh=("ego_controls",))


@torch.no_grad()
def encode_windows(model: PFPModel, data: Paths, *, windows: int, seed: int = 0, batch_size: int = 64,
                   progress: bool = True) -> TensorDict:
    """z_t and the controls of ``windows`` fixed windows of ``data`` (uniform, drawn with ``seed``: those of
    :func:`~pfp_rl.data.sources.fixed_batches`), the model's perception and dynamics run once on each window's T past
    frames, one batch in memory at a time, on the model's device; the windows are kept on the CPU (see the
    module's shapes)."""
    cfg = model.config.data
    t, p, n_f = cfg.past_frames, cfg.present_index, cfg.future_frames
    if p < 1:
        raise ValueError("The forecast reads the controls applied over the last frame: data.past_frames >= 2.")
    model.eval()
    device = next(model.parameters()).device
    parts = []
    batches = iter_fixed_batches(data, model.config, sequences=windows, batch_size=batch_size, seed=seed)
    for batch in tqdm(batches, total=math.ceil(windows / batch_size), desc="encode windows", unit="batch",
                      disable=not progress):
        context = TensorDict({k: batch.get(k)[:, :t] for k in (keys.PIXELS, keys.COMMAND, keys.SPEED, keys.STEERING)},
                             batch_size=batch.batch_size)
        encoded = model.encode_context(context.to(device))
        speed, steering = batch.get(keys.SPEED), batch.get(keys.STEERING)
        parts.append(TensorDict({
            "dynamics": encoded.get(keys.DYNAMICS)[:, p].cpu(), "command": batch.get(keys.COMMAND)[:, p],
            "speed": speed[:, p - 1], "steering": steering[:, p - 1],
            "future_speed": speed[:, p : p + n_f], "future_steering": steering[:, p : p + n_f],
        }, batch_size=batch.batch_size))
    return torch.cat(parts)


def forecast_loss(forecaster: torch.nn.Module, windows: TensorDict, *, speed_scale: float,
                  steering_scale: float) -> torch.Tensor:
    """The batch mean of :func:`~pfp_rl.objectives.terms.ego_control_loss` of ``forecaster`` (a predictor or the
    ensemble) on encoded windows; ``forecaster=None`` scores the last applied controls held."""
    if forecaster is None:
        n_f = windows.get("future_speed").shape[-2]
        forecast = [windows.get(k).unsqueeze(-2).expand(-1, n_f, -1) for k in ("speed", "steering")]
    else:
        windows = windows.to(next(forecaster.parameters()).device)
        forecast = forecaster(windows.get("dynamics"), windows.get("command"), windows.get("speed"),
                              windows.get("steering"))
    return ego_control_loss(*forecast, windows.get("future_speed"), windows.get("future_steering"),
                            speed_scale=speed_scale, steering_scale=steering_scale).mean()


def fit_ego_forecast(model: PFPModel, windows: TensorDict, *, steps: int = 3000, batch_size: int = 64,
                     lr: float = 1e-3, weight_decay: float = 0.05, feature_noise: float = 0.5,
                     full_quantile: float = 0.95, none_quantile: float = 0.99, seed: int = 0,
                     progress: bool = True) -> ForecastFitResult:
    """Fit ``model``'s forecast (a :func:`with_forecast` model) on :func:`encode_windows`' ``windows``, in place.

    Each member starts afresh (its last layer zero) and takes ``steps`` AdamW steps of ``batch_size`` windows
    drawn from its own bootstrap of them (all of them for a single member), z_t plus Gaussian noise of std
    ``feature_noise``; the gate is then fitted on every window's z_t (full below the ``full_quantile`` of their
    distances, closed above the ``none_quantile``). Nothing else in the model changes.
    """
    if not model.config.decoder.forecasts_ego_controls:
        raise ValueError("fit_ego_forecast fits the forecast of a model with decoder.odometry_controls='predicted'; "
                         "make one with with_forecast(model).")
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}.")
    ensemble, ctl = model.parts["ego_controls"], model.config.control
    scales = dict(speed_scale=ctl.speed_scale, steering_scale=ctl.steering_scale)
    n = windows.batch_size[0]
    generator = torch.Generator().manual_seed(seed)
    result = ForecastFitResult(steps=steps, windows=n, last_controls_loss=float(forecast_loss(None, windows, **scales)))
    tenth = max(steps // 10, 1)
    for k, member in enumerate(ensemble.members):
        torch.manual_seed(seed * 1000 + k)
        member.reset_parameters()
        member.train()
        rows = torch.randint(0, n, (n,), generator=generator) if len(ensemble.members) > 1 else torch.arange(n)
        optimiser = torch.optim.AdamW(member.parameters(), lr=lr, weight_decay=weight_decay)
        losses = []
        bar = tqdm(range(steps), desc=f"fit forecast {k + 1}/{len(ensemble.members)}", unit="step",
                   disable=not progress)
        for _ in bar:
            batch = windows[rows[torch.randint(0, n, (batch_size,), generator=generator)]].clone()
            if feature_noise > 0:  # drawn on the CPU: the same fit on any device
                z = batch.get("dynamics")
                batch.set("dynamics", z + feature_noise * torch.randn(z.shape, generator=generator, dtype=z.dtype))
            loss = forecast_loss(member, batch, **scales)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
        bar.close()
        member.eval()
        result.member_loss_start.append(sum(losses[:tenth]) / tenth)
        result.member_loss_end.append(sum(losses[-tenth:]) / tenth)
    result.gate = ensemble.familiarity.fit(windows.get("dynamics").to(ensemble.familiarity.mean.device),
                                           full_quantile=full_quantile, none_quantile=none_quantile)
    model.eval()
    return result
