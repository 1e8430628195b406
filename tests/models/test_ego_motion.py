"""The ego's forecast controls (decoder.odometry_controls="predicted"): the predictor, the model's view moving along
them, its loss, its causality and that its gradient stays out of the world model."""
import pytest
import torch

from pfp_rl import keys
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models.ego_motion import EgoControlEnsemble, EgoControlPredictor
from pfp_rl.models.pfp_model import build_model
from pfp_rl.objectives import PFPLoss
from pfp_rl.objectives.terms import ego_control_loss

# 0.3 px down the view per m/s, a turn of 0.5 rad per (m/s * tan(steering)): the shape of the real map
ODOMETRY_MAP = torch.tensor([[0.0, 0.5], [0.0, 0.0], [0.3, 0.0]])


def _model(controls: str):
    config = PFPConfig.preset("debug").replace(
        decoder={"present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": controls})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(ODOMETRY_MAP)
    return model, config


def _batch(config, seed: int = 1):
    batch = random_batch(config, 2, seed=seed)
    g = torch.Generator().manual_seed(seed)
    s = batch.get(keys.SPEED).shape
    return batch.update({keys.SPEED: 4.0 + 4.0 * torch.rand(s, generator=g),
                         keys.STEERING: 0.1 * (torch.rand(s, generator=g) - 0.5)})


def test_an_untrained_predictor_forecasts_the_last_applied_controls():
    head = EgoControlPredictor(8, future_frames=4, num_commands=4, speed_scale=2.6, steering_scale=0.2)
    v, theta = head(torch.randn(2, 8, 8, 8), torch.tensor([2, 0]), torch.tensor([[7.0], [3.0]]),
                    torch.tensor([[-0.2], [0.1]]))
    assert v.shape == theta.shape == (2, 4, 1)
    assert v[..., 0].tolist() == [[7.0] * 4, [3.0] * 4]
    assert torch.allclose(theta[..., 0], torch.tensor([[-0.2] * 4, [0.1] * 4]))


def test_the_predictor_refuses_controls_of_the_wrong_shape():
    head = EgoControlPredictor(8, future_frames=4, num_commands=4)
    with pytest.raises(ValueError, match=r"controls applied over the last frame: speed and steering \[\*, 1\] = \(1, 1\)"):
        head(torch.zeros(1, 8, 8, 8), torch.tensor([0]), torch.zeros(1, 3, 1), torch.zeros(1, 3, 1))


def test_at_step_zero_the_forecasting_model_predicts_exactly_what_the_last_controls_model_does():
    predicted, config = _model("predicted")
    last, _ = _model("last")
    for name, part in last.parts.items():
        part.load_state_dict(predicted.parts[name].state_dict())
    batch = _batch(config)
    with torch.no_grad():
        a = predicted.with_latent_source("none")(batch.clone())
        b = last.with_latent_source("none")(batch.clone())
    for key in (keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW):
        assert torch.equal(a.get(key), b.get(key))
    p = config.data.present_index
    assert torch.equal(a.get(keys.EGO_SPEED), batch.get(keys.SPEED)[:, p - 1 : p].expand(-1, config.data.future_frames, -1))


def test_each_future_frame_moves_along_its_own_forecast_control():
    model, config = _model("predicted")
    head = model.parts["ego_controls"].members[0]
    n_f = config.data.future_frames
    with torch.no_grad():  # forecast: +1 m/s per frame, then straight: the frames' flows grow by 0.3 px each
        head.residual.bias.copy_(torch.stack([torch.arange(1, n_f + 1) / head.scales[0], torch.zeros(n_f)], -1).flatten())
    batch = _batch(config).update({keys.STEERING: torch.zeros(2, config.data.sequence_length, 1)})
    with torch.no_grad():
        out = model.with_latent_source("none")(batch)
    last = batch.get(keys.SPEED)[:, config.data.present_index - 1, 0]
    growth = (last[:, None] + torch.arange(1, n_f + 1)) / (last[:, None] + 1)  # [B, N_f]
    flow = out.get(keys.PRED_FLOW)[:, :, 1]  # [B, N_f, H, W]: 0.3 px per m/s, times 1 - p(ego) on every pixel
    assert flow[:, 0].abs().min().item() > 0 and flow[:, :, :, :].isfinite().all()
    assert torch.allclose(flow, flow[:, :1] * growth[:, :, None, None], rtol=1e-4)


def test_the_forecast_reads_nothing_after_the_present():
    model, config = _model("predicted")
    with torch.no_grad():
        model.parts["ego_controls"].members[0].residual.weight.normal_()
    batch = _batch(config)
    later = batch.clone()
    p = config.data.present_index
    for key in (keys.SPEED, keys.STEERING):
        value = later.get(key).clone()
        value[:, p:] = 100.0
        later.set(key, value)
    later.set(keys.PIXELS, torch.cat([batch.get(keys.PIXELS)[:, : p + 1], 255 - batch.get(keys.PIXELS)[:, p + 1 :]], 1))
    with torch.no_grad():
        a = model.with_latent_source("none")(batch)
        b = model.with_latent_source("none")(later)
    assert not torch.equal(a.get(keys.EGO_SPEED), batch.get(keys.SPEED)[:, p - 1 : p].expand_as(a.get(keys.EGO_SPEED)))
    assert torch.equal(a.get(keys.EGO_SPEED), b.get(keys.EGO_SPEED))
    assert torch.equal(a.get(keys.EGO_STEERING), b.get(keys.EGO_STEERING))
    assert torch.equal(a.get(keys.PRED_FLOW), b.get(keys.PRED_FLOW))


def test_the_ego_control_loss_on_a_hand_computed_case():
    speed_hat = torch.tensor([[[4.0], [5.0]]])
    speed = torch.tensor([[[5.3], [5.0]]])
    steer_hat = torch.tensor([[[0.0], [0.1]]])
    steer = torch.tensor([[[0.05], [0.0]]])
    # frame 1: (1.3 / 2.6)^2 + (0.05 / 0.2)^2 = 0.25 + 0.0625; frame 2: 0 + (0.1 / 0.2)^2 = 0.25
    value = ego_control_loss(speed_hat, steer_hat, speed, steer, speed_scale=2.6, steering_scale=0.2)
    assert value.item() == pytest.approx((0.3125 + 0.25) / 2, rel=1e-6)


def test_the_pfp_loss_trains_the_forecast_on_the_future_controls_and_nothing_else_with_it():
    model, config = _model("predicted")
    model.train()
    loss_fn = PFPLoss.from_config(model, config)
    batch = _batch(config)
    losses = loss_fn(batch)
    assert "loss_ego_controls" in losses.keys()
    # at step 0 the forecast is the last controls: the loss is that forecast's error against frames p .. p + N_f - 1
    p, n_f = config.data.present_index, config.data.future_frames
    speed, steering = batch.get(keys.SPEED), batch.get(keys.STEERING)
    expected = ego_control_loss(speed[:, p - 1 : p].expand(-1, n_f, -1), steering[:, p - 1 : p].expand(-1, n_f, -1),
                                speed[:, p : p + n_f], steering[:, p : p + n_f], speed_scale=config.control.speed_scale,
                                steering_scale=config.control.steering_scale).mean()
    assert losses["loss_ego_controls"].item() == pytest.approx(expected.item(), rel=1e-5)
    losses["loss_ego_controls"].backward()
    for name, part in model.parts.items():
        touched = any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in part.parameters())
        assert touched == (name == "ego_controls"), name
    last, config = _model("last")
    assert "loss_ego_controls" not in PFPLoss.from_config(last.train(), config)(batch).keys()


def _model_forecasting_a_constant_step():
    """A ``"predicted"`` model whose forecast is the last controls + 1 m/s and + 0.1 rad at every frame."""
    model, config = _model("predicted")
    head = model.parts["ego_controls"].members[0]
    with torch.no_grad():
        head.residual.bias.copy_((torch.tensor([1.0, 0.1]) / head.scales).repeat(config.data.future_frames))
    return model, config


def test_above_the_top_speed_the_forecast_fades_out_to_the_last_controls():
    model, config = _model_forecasting_a_constant_step()
    n_f, p = config.data.future_frames, config.data.present_index
    gated = type(model)(config.replace(decoder={"forecast_top_speed": 10.0}), model.parts, "none")
    batch = _batch(config)
    for last, weight in ((8.0, 1.0), (12.5, 0.5), (15.0, 0.0), (25.0, 0.0)):
        speed = batch.get(keys.SPEED).clone()
        speed[:, p - 1] = last
        with torch.no_grad():
            out = gated(batch.clone().set(keys.SPEED, speed))
        assert torch.allclose(out.get(keys.EGO_SPEED)[..., 0], torch.full((2, n_f), last + weight))
        steer = batch.get(keys.STEERING)[:, p - 1 : p, 0].expand(-1, n_f)
        assert torch.allclose(out.get(keys.EGO_STEERING)[..., 0], steer + 0.1 * weight)
    with pytest.raises(ValueError, match="forecast_top_speed is a speed in m/s > 0"):
        config.replace(decoder={"forecast_top_speed": 0})


def test_the_forecast_gain_shrinks_the_residuals_toward_the_last_controls():
    model, config = _model_forecasting_a_constant_step()
    n_f, p = config.data.future_frames, config.data.present_index
    batch = _batch(config)
    speed = batch.get(keys.SPEED).clone()
    speed[:, p - 1] = 12.5  # half-way through forecast_top_speed=10's fade
    batch.set(keys.SPEED, speed)
    steer = batch.get(keys.STEERING)[:, p - 1 : p, 0].expand(-1, n_f)
    for gain, top_speed, kept in ((0.0, None, 0.0), (0.25, None, 0.25), (1.0, None, 1.0), (0.5, 10.0, 0.25)):
        shrunk = type(model)(config.replace(decoder={"forecast_gain": gain, "forecast_top_speed": top_speed}),
                             model.parts, "none")
        with torch.no_grad():
            out = shrunk(batch.clone())
        assert torch.allclose(out.get(keys.EGO_SPEED)[..., 0], torch.full((2, n_f), 12.5 + kept)), (gain, top_speed)
        assert torch.allclose(out.get(keys.EGO_STEERING)[..., 0], steer + 0.1 * kept), (gain, top_speed)
    for bad in (-0.1, 1.5, True, "half"):
        with pytest.raises(ValueError, match=r"forecast_gain is the share of .* kept, in \[0, 1\]"):
            config.replace(decoder={"forecast_gain": bad})


def test_the_speed_gain_shrinks_the_speed_forecast_alone():
    model, config = _model_forecasting_a_constant_step()
    n_f, p = config.data.future_frames, config.data.present_index
    batch = _batch(config)
    last_speed = batch.get(keys.SPEED)[:, p - 1 : p, 0].expand(-1, n_f)
    steer = batch.get(keys.STEERING)[:, p - 1 : p, 0].expand(-1, n_f)
    for speed_gain, gain, speed_kept, steering_kept in ((0.0, 1.0, 0.0, 1.0), (0.5, 1.0, 0.5, 1.0),
                                                         (0.5, 0.5, 0.25, 0.5), (1.0, 1.0, 1.0, 1.0)):
        shrunk = type(model)(config.replace(decoder={"forecast_speed_gain": speed_gain, "forecast_gain": gain}),
                             model.parts, "none")
        with torch.no_grad():
            out = shrunk(batch.clone())
        assert torch.allclose(out.get(keys.EGO_SPEED)[..., 0], last_speed + speed_kept), (speed_gain, gain)
        assert torch.allclose(out.get(keys.EGO_STEERING)[..., 0], steer + 0.1 * steering_kept), (speed_gain, gain)
    for bad in (-0.1, 1.5, True, "half"):
        with pytest.raises(ValueError, match=r"forecast_speed_gain is the share of .* kept, in \[0, 1\]"):
            config.replace(decoder={"forecast_speed_gain": bad})


def test_predicted_controls_need_the_odometry():
    with pytest.raises(ValueError, match="odometry_controls='predicted' forecasts the controls the odometry reads"):
        PFPConfig.preset("debug").replace(decoder={"odometry_controls": "predicted"})


def test_the_ensemble_averages_its_members_and_its_gate_falls_back_to_the_last_controls():
    torch.manual_seed(0)
    ensemble = EgoControlEnsemble(8, members=3, future_frames=4, num_commands=4, speed_scale=2.6, steering_scale=0.2)
    with torch.no_grad():
        for member in ensemble.members:
            member.residual.weight.normal_()
    z, command = torch.randn(2, 8, 8, 8), torch.tensor([1, 3])
    speed, steering = torch.tensor([[7.0], [3.0]]), torch.tensor([[-0.2], [0.1]])
    members = [member(z, command, speed, steering) for member in ensemble.members]
    mean = [torch.stack([m[i] for m in members]).mean(0) for i in range(2)]
    out = ensemble(z, command, speed, steering)
    assert all(torch.equal(a, b) for a, b in zip(out, mean))  # unfitted gate: open
    single = EgoControlEnsemble(8, members=1, future_frames=4, num_commands=4)
    assert all(torch.equal(a, b) for a, b in zip(single(z, command, speed, steering),
                                                  single.members[0](z, command, speed, steering)))
    ensemble.familiarity.fit(torch.randn(64, 8, 8, 8) * 0.01)  # z, far from these windows: gate closed for both
    gated = ensemble(z, command, speed, steering)
    assert torch.equal(gated[0][..., 0], speed.expand(-1, 4)) and torch.equal(gated[1][..., 0], steering.expand(-1, 4))
    ensemble.familiarity.fit(z.repeat(16, 1, 1, 1) + 0.001 * torch.randn(32, 8, 8, 8))  # z itself: open
    assert all(torch.allclose(a, b) for a, b in zip(ensemble(z, command, speed, steering), mean))


def test_below_the_stopped_speed_the_speed_forecast_holds_the_last_speed():
    model, config = _model_forecasting_a_constant_step()  # the forecast: +1 m/s and +0.1 rad on the last controls
    n_f, p = config.data.future_frames, config.data.present_index
    floored = type(model)(config.replace(decoder={"forecast_stopped_speed": 0.5, "forecast_speed_gain": 0.5}),
                          model.parts, "none")
    batch = _batch(config)
    steer = batch.get(keys.STEERING)[:, p - 1 : p, 0].expand(-1, n_f)
    for last, speed_kept in ((0.0, 0.0), (0.5, 0.0), (0.75, 0.25), (1.0, 0.5), (6.0, 0.5)):  # times the speed gain
        speed = batch.get(keys.SPEED).clone()
        speed[:, p - 1] = last
        with torch.no_grad():
            out = floored(batch.clone().set(keys.SPEED, speed))
        assert torch.allclose(out.get(keys.EGO_SPEED)[..., 0], torch.full((2, n_f), last + speed_kept)), last
        assert torch.allclose(out.get(keys.EGO_STEERING)[..., 0], steer + 0.1)  # the steering's residuals stay
    for bad in (0, -1.0, True, "slow"):
        with pytest.raises(ValueError, match="forecast_stopped_speed is a speed in m/s > 0"):
            config.replace(decoder={"forecast_stopped_speed": bad})
