"""The ego's forecast fitted after the world model (pfp_rl.training.forecast_fit, `pfp-rl fit-forecast`): the copy
that reads it starts at the last controls' futures, the windows hold what the data say, fitting learns a forecast
the last controls cannot make and changes nothing else, and `fit-forecast` (or `train --fit-forecast`, after
the world model) writes a model that loads."""
import json
import shutil

import pytest
import torch
from tensordict import TensorDict

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models.pfp_model import build_model
from pfp_rl.training.checkpoint import load_model, save_checkpoint
from pfp_rl.training.forecast_fit import encode_windows, fit_ego_forecast, forecast_loss, with_forecast

CFG = PFPConfig.preset("debug").replace(
    decoder={"present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": "last"})


def _world_model(config=CFG):
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, 0.5], [0.0, 0.0], [0.3, 0.0]]))
    return model


def _windows(n: int = 256, seed: int = 0) -> TensorDict:
    """Encoded windows whose future steering is the last one + 0.1 rad where the command is 1, else the last."""
    g = torch.Generator().manual_seed(seed)
    c_d, n_f = CFG.dynamics.out_channels, CFG.data.future_frames
    command = torch.randint(0, 2, (n,), generator=g)
    speed, steering = 4.0 + 4.0 * torch.rand(n, 1, generator=g), 0.1 * torch.randn(n, 1, generator=g)
    return TensorDict({"dynamics": torch.randn(n, c_d, 8, 8, generator=g), "command": command, "speed": speed,
                       "steering": steering, "future_speed": speed.unsqueeze(-2).expand(-1, n_f, -1).clone(),
                       "future_steering": (steering + 0.1 * command[:, None].float()).unsqueeze(-2)
                       .expand(-1, n_f, -1).clone()}, batch_size=[n])


def test_before_fitting_the_forecasting_copy_predicts_the_world_models_futures_exactly():
    world = _world_model()
    model = with_forecast(world, members=3, top_speed=10.0)
    assert model.config.decoder.odometry_controls == "predicted" and model.config.decoder.forecast_members == 3
    assert model.config.replace(decoder={"odometry_controls": "last", "forecast_members": 1,
                                         "forecast_top_speed": None}) == world.config
    batch = random_batch(CFG, 2, seed=1)
    with torch.no_grad():
        a = world.with_latent_source("none")(batch.clone())
        b = model.with_latent_source("none")(batch.clone())
    for key in (keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW):
        assert torch.equal(a.get(key), b.get(key)), key


def test_with_forecast_refuses_a_model_that_reads_the_next_controls():
    with pytest.raises(ValueError, match="odometry_controls='next'"):
        with_forecast(_world_model(CFG.replace(decoder={"odometry_controls": "next"})))


def test_fitting_learns_what_the_last_controls_miss_and_changes_nothing_else():
    model = with_forecast(_world_model(), members=2)
    before = {name: {k: v.clone() for k, v in part.state_dict().items()} for name, part in model.parts.items()}
    train, heldout = _windows(256, seed=0), _windows(128, seed=1)
    result = fit_ego_forecast(model, train, steps=300, feature_noise=0.1, progress=False)
    # the last controls miss 0.1 rad on the windows of command 1 (about half): (0.1 / s_theta)^2 on each of those
    scales = dict(speed_scale=CFG.control.speed_scale, steering_scale=CFG.control.steering_scale)
    share = heldout.get("command").float().mean().item()
    assert forecast_loss(None, heldout, **scales).item() == pytest.approx(
        share * (0.1 / CFG.control.steering_scale) ** 2, rel=1e-4)
    assert result.last_controls_loss == pytest.approx(forecast_loss(None, train, **scales).item())
    with torch.no_grad():
        fitted = forecast_loss(model.parts["ego_controls"], heldout, **scales).item()
    assert fitted < 0.25 * forecast_loss(None, heldout, **scales).item()
    assert all(end < start for start, end in zip(result.member_loss_start, result.member_loss_end))
    assert 0 < result.gate["full_below"] < result.gate["none_above"] < float("inf")
    for name, part in model.parts.items():
        if name != "ego_controls":
            assert all(torch.equal(v, before[name][k]) for k, v in part.state_dict().items()), name
    one, two = model.parts["ego_controls"].members
    assert not torch.equal(one.residual.weight, two.residual.weight)  # each member its own bootstrap


def test_fitting_needs_a_forecasting_model():
    with pytest.raises(ValueError, match="with_forecast"):
        fit_ego_forecast(_world_model(), _windows(), progress=False)


def test_encoded_windows_hold_the_present_dynamics_and_the_datas_controls(tiny_intersection):
    world = _world_model()
    windows = encode_windows(world, [tiny_intersection], windows=5, batch_size=4, progress=False)
    p, n_f = CFG.data.present_index, CFG.data.future_frames
    assert windows.batch_size == (5,) and windows.get("dynamics").shape == (5, CFG.dynamics.out_channels, 8, 8)
    assert windows.get("future_speed").shape == windows.get("future_steering").shape == (5, n_f, 1)
    from pfp_rl.data.sources import fixed_batches

    batch = fixed_batches([tiny_intersection], CFG, sequences=5, batch_size=4, seed=0)[0]
    with torch.no_grad():
        dynamics = world.encode_context(batch.clone()).get(keys.DYNAMICS)[:, p]
    assert torch.allclose(windows.get("dynamics")[:4], dynamics, atol=1e-5)
    assert torch.equal(windows.get("speed")[:4], batch.get(keys.SPEED)[:, p - 1])
    assert torch.equal(windows.get("future_steering")[:4], batch.get(keys.STEERING)[:, p : p + n_f])
    assert torch.equal(windows.get("command")[:4], batch.get(keys.COMMAND)[:, p])


def test_cli_fit_forecast_writes_a_model_that_forecasts(tiny_intersection, tmp_path, run_cli):
    checkpoint = save_checkpoint(tmp_path / "world.pt", model=_world_model(), rng=False)
    proc = run_cli("fit-forecast", "--checkpoint", checkpoint, "--data", tiny_intersection, "--eval-data",
                   tiny_intersection, "--windows", "64", "--members", "2", "--steps", "5", "--out", tmp_path / "run",
                   "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["windows"] == 64 and len(summary["member_loss_end"]) == 2 and "heldout_loss" in summary
    model = load_model(summary["checkpoint"])
    assert model.config.decoder.forecast_members == 2 and model.parts["ego_controls"].familiarity.fitted
    assert model.config.decoder.forecast_top_speed == summary["top_speed"] > 0
    assert "against the last controls'" in proc.stdout


def test_cli_fit_forecast_refuses_a_model_that_reads_the_next_controls(tiny_intersection, tmp_path, run_cli):
    checkpoint = save_checkpoint(tmp_path / "next.pt", rng=False,
                                 model=_world_model(CFG.replace(decoder={"odometry_controls": "next"})))
    proc = run_cli("fit-forecast", "--checkpoint", checkpoint, "--data", tiny_intersection, "--out", tmp_path / "run")
    assert proc.returncode == 2 and "odometry_controls='next'" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


WORLD_MODEL_OPTIONS = ("--set", "decoder.present_path=warp", "--set", "decoder.pinned_class=4", "--set",
                       "decoder.odometry=true", "--set", "decoder.odometry_controls=last")


def test_cli_train_fit_forecast_trains_the_world_model_then_fits_its_forecast(tiny_intersection, tmp_path, run_cli):
    out = tmp_path / "run"
    proc = run_cli("train", "--data", tiny_intersection, "--preset", "debug", *WORLD_MODEL_OPTIONS, "--steps", "4",
                   "--batch-size", "2", "--pretrain-steps", "2", "--fit-forecast", "--forecast-windows", "32",
                   "--forecast-steps", "5", "--time-budget", "30", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "forecast" / "summary.json").read_text())
    assert summary["started_from"] == str(out / "checkpoints" / "latest.pt")
    assert summary["settings"]["windows"] == summary["windows"] == 32 and summary["settings"]["steps"] == 5
    assert len(summary["member_loss_end"]) == summary["settings"]["members"] == 5
    model = load_model(summary["checkpoint"])
    assert model.config.decoder.odometry_controls == "predicted" and model.parts["ego_controls"].familiarity.fitted
    world = load_model(out / "checkpoints" / "latest.pt")
    assert world.config.decoder.odometry_controls == "last"
    trained, fitted = world.parts["dynamics"].state_dict(), model.parts["dynamics"].state_dict()
    assert all(torch.equal(trained[name], fitted[name]) for name in trained)  # the fit trains the forecast alone
    assert f"the model to use: {summary['checkpoint']}" in proc.stdout


def test_cli_train_fit_forecast_fits_on_forecast_data_too(tiny_intersection, tmp_path, run_cli):
    more = tmp_path / "more_intersection"
    shutil.copytree(tiny_intersection, more)
    out = tmp_path / "run"
    proc = run_cli("train", "--data", tiny_intersection, "--preset", "debug", *WORLD_MODEL_OPTIONS, "--steps", "2",
                   "--batch-size", "2", "--pretrain-steps", "2", "--fit-forecast", "--forecast-data", more,
                   "--forecast-windows", "32", "--forecast-steps", "2", "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "forecast" / "summary.json").read_text())
    assert summary["data"] == [str(tiny_intersection), str(more)]  # the forecast's windows come from both


@pytest.mark.parametrize("options, message", [
    ((), "decoder.odometry=False"),  # the debug preset's odometry cannot read a forecast
    ((*WORLD_MODEL_OPTIONS, "--time-budget", "4"), "leaves no training time after --forecast-reserve 5"),
])
def test_cli_train_fit_forecast_refuses_before_training(tiny_intersection, tmp_path, run_cli, options, message):
    proc = run_cli("train", "--data", tiny_intersection, "--preset", "debug", *options, "--steps", "4",
                   "--fit-forecast", "--out", tmp_path / "run", "--no-progress")
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_cli_train_refuses_forecast_data_without_the_fit(tiny_intersection, tmp_path, run_cli):
    proc = run_cli("train", "--data", tiny_intersection, "--preset", "debug", "--steps", "2", "--forecast-data",
                   tiny_intersection, "--out", tmp_path / "run", "--no-progress")
    assert proc.returncode == 2 and "add --fit-forecast" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()
