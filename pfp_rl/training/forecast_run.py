"""One fit of the ego's control forecast from a checkpoint to a checkpoint: what ``pfp-rl fit-forecast`` runs, and
``pfp-rl train --fit-forecast`` after its world model (:mod:`pfp_rl.training.forecast_fit` is the fit itself).

Writes ``out/checkpoints/latest.pt`` (the world model's weights with the fitted forecast and gate) and
``out/summary.json``; returns that summary.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from pfp_rl.data.sources import Paths, dataset_paths
from pfp_rl.training.checkpoint import load_model, save_checkpoint
from pfp_rl.training.forecast_fit import (check_forecastable, encode_windows, fit_ego_forecast, forecast_loss,
                                          with_forecast)

__all__ = ["ForecastFitSettings", "describe_fit", "fit_forecast_run"]


@dataclass(frozen=True)
class ForecastFitSettings:
    """The fit's settings (``pfp-rl fit-forecast``'s options and defaults). ``top_speed``: m/s, ``"data"`` (the encoded
    windows' 99th percentile of speed) or None (no limit)."""

    members: int = 5
    windows: int = 8192
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    feature_noise: float = 0.5
    top_speed: float | str | None = "data"
    seed: int = 0


def fit_forecast_run(checkpoint: str | Path, data: Paths, out: str | Path, *,
                     settings: ForecastFitSettings = ForecastFitSettings(), eval_data: Paths | None = None,
                     device: str | torch.device = "cpu", progress: bool = True) -> dict:
    """Fit a forecast on ``checkpoint``'s world model (frozen) from the windows of ``data``; with ``eval_data``, also
    the forecast's loss beside the last controls' on 256 of its windows. Raises a ValueError before any encoding
    for a model whose odometry cannot read a forecast (:func:`~pfp_rl.training.forecast_fit.check_forecastable`)."""
    world = load_model(checkpoint, device=device)
    check_forecastable(world.config)  # before minutes of encoding
    windows = encode_windows(world, data, windows=settings.windows, seed=settings.seed, progress=progress)
    top_speed = settings.top_speed
    if top_speed == "data":  # the fastest the fitted windows go, bar the top percent
        top_speed = round(float(torch.quantile(windows.get("speed").flatten(), 0.99)), 2)
    model = with_forecast(world, members=settings.members, top_speed=top_speed).to(device)
    result = fit_ego_forecast(model, windows, steps=settings.steps, batch_size=settings.batch_size, lr=settings.lr,
                              weight_decay=settings.weight_decay, feature_noise=settings.feature_noise,
                              seed=settings.seed, progress=progress)
    summary = {"started_from": str(checkpoint), "data": [str(p) for p in dataset_paths(data)], "top_speed": top_speed,
               "settings": asdict(settings),
               **{k: getattr(result, k) for k in ("steps", "windows", "last_controls_loss", "member_loss_start",
                                                  "member_loss_end", "gate")}}
    if eval_data:
        heldout = encode_windows(world, eval_data, windows=256, seed=1234, progress=False)
        scales = dict(speed_scale=model.config.control.speed_scale, steering_scale=model.config.control.steering_scale)
        with torch.no_grad():
            summary["heldout_loss"] = {"last_controls": float(forecast_loss(None, heldout, **scales)),
                                       "forecast": float(forecast_loss(model.parts["ego_controls"], heldout, **scales))}
    out = Path(out)
    path = save_checkpoint(out / "checkpoints" / "latest.pt", model=model.cpu(), step=settings.steps, rng=False,
                           extra={"perception_frozen": model.perception_frozen, "forecast_from": str(checkpoint)})
    summary["checkpoint"] = str(path)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def describe_fit(summary: dict) -> str:
    """One line on a :func:`fit_forecast_run` summary: the losses against the last controls' and the gate."""
    ends = summary["member_loss_end"]
    held = ""
    if "heldout_loss" in summary:
        held = (f"; held-out {summary['heldout_loss']['forecast']:.3f} against the last controls' "
                f"{summary['heldout_loss']['last_controls']:.3f}")
    return (f"forecast loss {sum(ends) / len(ends):.3f} on the fitted windows against the last controls' "
            f"{summary['last_controls_loss']:.3f}{held}; gate full below a distance of "
            f"{summary['gate']['full_below']:.0f}, closed above {summary['gate']['none_above']:.0f}; wrote "
            f"{summary['checkpoint']}")
