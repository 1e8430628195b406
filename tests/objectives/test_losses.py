"""Losses of section 3.6: each term against hand-computed values, then the LossModules' wiring."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model
from pfp_rl.objectives import ConditionalImitationLoss, PFPLoss
from pfp_rl.objectives.terms import (
    control_loss,
    diagonal_gaussian_kl,
    discounted_sum,
    huber_flow_loss,
    scale_invariant_depth_loss,
    top_k_cross_entropy,
)

CFG = PFPConfig.preset("debug")  # T = 3, N_f = 4, N_c = 3, S = 7
T, N_F, N_C = CFG.data.past_frames, CFG.data.future_frames, CFG.data.control_horizon
LOSS_KEYS = {"loss_segmentation", "loss_depth", "loss_flow", "loss_kl", "loss_control"}
CONTROL_KEYS = [keys.CONTROL_SPEED, keys.CONTROL_ACCELERATION, keys.CONTROL_STEERING, keys.CONTROL_STEERING_RATE]


# --- pure terms -------------------------------------------------------------------------------


def _two_pixel_logits():
    # pixel a: logits (0, 0) -> CE = log 2; pixel b: logits (log 3, 0) -> CE = -log(3/4) = log(4/3)
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]]).view(1, 2, 1, 2)
    return logits, torch.zeros(1, 1, 2, dtype=torch.long)


def test_top_k_ce_at_k_1_is_plain_mean_ce():
    logits, target = _two_pixel_logits()
    expected = (math.log(2) + math.log(4 / 3)) / 2
    torch.testing.assert_close(top_k_cross_entropy(logits, target, k_ratio=1.0), torch.tensor([expected]))
    x, y = torch.randn(3, 5, 4, 4), torch.randint(0, 5, (3, 4, 4))
    plain = F.cross_entropy(x, y, reduction="none").flatten(1).mean(1)
    torch.testing.assert_close(top_k_cross_entropy(x, y, k_ratio=1.0), plain)


def test_top_k_ce_keeps_hardest_pixels():
    logits, target = _two_pixel_logits()
    # k = ceil(0.5 * 2) = 1: only pixel a, log 2 > plain mean
    hard = top_k_cross_entropy(logits, target, k_ratio=0.5)
    torch.testing.assert_close(hard, torch.tensor([math.log(2)]))
    assert hard > top_k_cross_entropy(logits, target, k_ratio=1.0)


def test_top_k_ce_count_is_not_rounded_up_by_float_error():
    # 0.3 * 10 = 3.0000000000000004 in float: k must be 3, not 4
    x, y = torch.randn(1, 3, 2, 5), torch.randint(0, 3, (1, 2, 5))
    ce = F.cross_entropy(x, y, reduction="none").flatten()
    expected = ce.sort(descending=True).values[:3].mean()
    torch.testing.assert_close(top_k_cross_entropy(x, y, k_ratio=0.3), expected.view(1))


def test_top_k_ce_ignore_index_and_empty_image():
    logits, target = _two_pixel_logits()
    target = torch.stack([torch.tensor([[-1, 0]]), torch.tensor([[-1, -1]])])  # [2, 1, 2]
    out = top_k_cross_entropy(logits.expand(2, -1, -1, -1), target, k_ratio=1.0)
    torch.testing.assert_close(out, torch.tensor([math.log(4 / 3), 0.0]))  # only pixel b; nothing


def test_depth_loss_hand_value_scale_invariance_and_mask():
    # R = log(e^[0, 1, 2]) - log 1 = [0, 1, 2]: mean(R^2) - mean(R)^2 = 5/3 - 1 = 2/3
    pred = torch.tensor([1.0, math.e, math.e**2, 5.0]).view(1, 1, 1, 4).requires_grad_()
    target = torch.tensor([1.0, 1.0, 1.0, 0.0]).view(1, 1, 1, 4)  # last pixel invalid (log 0 = -inf)
    valid = torch.tensor([True, True, True, False]).view(1, 1, 1, 4)
    loss = scale_invariant_depth_loss(pred, target, valid)
    torch.testing.assert_close(loss, torch.tensor([2 / 3]))
    torch.testing.assert_close(scale_invariant_depth_loss(7.0 * pred, target, valid), loss)
    loss.sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[..., 3] == 0
    none_valid = scale_invariant_depth_loss(pred, target, torch.zeros_like(valid))
    torch.testing.assert_close(none_valid, torch.tensor([0.0]))


def test_huber_flow_hand_value_with_mask():
    # errors: pixel 0 = (0.5, 0), pixel 1 = (3, 0); delta 1: 0.5 * 0.5^2 = 0.125, 1 * (3 - 0.5) = 2.5
    pred = torch.tensor([[0.5, 3.0], [0.0, 0.0]]).view(1, 2, 1, 2)
    target = torch.zeros(1, 2, 1, 2)
    both = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    torch.testing.assert_close(huber_flow_loss(pred, target, both, delta=1.0), torch.tensor([(0.125 + 2.5) / 4]))
    first = torch.tensor([True, False]).view(1, 1, 1, 2)
    target_nan = target.clone()
    target_nan[0, :, 0, 1] = float("nan")  # masked out: must not leak
    torch.testing.assert_close(huber_flow_loss(pred, target_nan, first, delta=1.0), torch.tensor([0.125 / 2]))


def test_discounted_sum():
    # 1 + 0.5 * 2 + 0.25 * 3 = 2.75; 4 + 0.5 * 0 + 0.25 * 8 = 6
    x = torch.tensor([[1.0, 2.0, 3.0], [4.0, 0.0, 8.0]])
    torch.testing.assert_close(discounted_sum(x, 0.5), torch.tensor([2.75, 6.0]))


def test_control_loss_two_steps():
    # v_hat = 1, vdot = 0.5, theta_hat = 0.1, thetadot = -0.1; targets v = (1.2, 1.0), theta = (0, 0.1)
    # i=0: (1.2 - 1)^2 + (0 - 0.1)^2 = 0.05; i=1: (1.0 - 1.5)^2 + (0.1 - 0.0)^2 = 0.26; 0.05 + 0.7 * 0.26
    out = control_loss(
        torch.tensor([[1.0]]), torch.tensor([[0.5]]), torch.tensor([[0.1]]), torch.tensor([[-0.1]]),
        torch.tensor([[[1.2], [1.0]]]), torch.tensor([[[0.0], [0.1]]]), 0.7,
    )
    torch.testing.assert_close(out, torch.tensor([0.05 + 0.7 * 0.26]))


def test_control_loss_normalised_by_the_data_scales():
    # same case, errors in units of s_v = 2 m/s and s_theta = 0.1 rad:
    # i=0: (0.2 / 2)^2 + (0.1 / 0.1)^2 = 1.01; i=1: (0.5 / 2)^2 + (0.1 / 0.1)^2 = 1.0625; 1.01 + 0.7 * 1.0625
    out = control_loss(
        torch.tensor([[1.0]]), torch.tensor([[0.5]]), torch.tensor([[0.1]]), torch.tensor([[-0.1]]),
        torch.tensor([[[1.2], [1.0]]]), torch.tensor([[[0.0], [0.1]]]), 0.7, speed_scale=2.0, steering_scale=0.1,
    )
    torch.testing.assert_close(out, torch.tensor([1.01 + 0.7 * 1.0625]))


def test_control_head_answers_in_physical_units_of_the_config():
    cfg = PFPConfig.preset("debug")
    scaled = cfg.replace(control={"speed_offset": 6.0, "speed_scale": 2.0, "steering_scale": 0.2})
    raw, normalised = build_model(cfg).parts["control"], build_model(scaled).parts["control"]
    normalised.load_state_dict(raw.state_dict())  # same weights: the units are not in the checkpoint
    z = torch.randn(3, cfg.dynamics.out_channels, 8, 8)
    expected = raw.eval()(z, torch.zeros(3, dtype=torch.long)) * torch.tensor([2.0, 2.0, 0.2, 0.2])
    expected[:, 0] += 6.0
    torch.testing.assert_close(normalised.eval()(z, torch.zeros(3, dtype=torch.long)), expected)


def test_pfp_loss_takes_the_control_units_from_the_config():
    cfg = PFPConfig.preset("debug").replace(control={"speed_scale": 2.5, "steering_scale": 0.3})
    loss = PFPLoss.from_config(build_model(cfg), cfg)
    assert (loss.control_speed_scale, loss.control_steering_scale) == (2.5, 0.3)
    with pytest.raises(ValueError, match="speed_scale must be > 0"):
        ConditionalImitationLoss(loss.model, present_index=0, control_horizon=2, speed_scale=0.0)


def test_kl_zero_for_equal_and_closed_form():
    loc, scale = torch.randn(3, 4), torch.rand(3, 4) + 0.1
    torch.testing.assert_close(diagonal_gaussian_kl(loc, scale, loc, scale), torch.zeros(3))
    # per dim: log(sp / sq) + (sq^2 + (mq - mp)^2) / (2 sp^2) - 1/2; dim 0: 0, dim 1: log(1/2) + 5/2 - 1/2
    kl = diagonal_gaussian_kl(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 2.0]), torch.zeros(2), torch.ones(2))
    torch.testing.assert_close(kl, torch.tensor(math.log(0.5) + 2.0))


# --- PFPLoss with an oracle stand-in: checks which frames are compared ------------------------


class Oracle(TensorDictModuleBase):
    """Predicts the true future (frames T..T+N_f-1) plus chosen errors; control from the true speeds."""

    def __init__(self, *, flow_offset=None, distributions=None, flow_key=keys.PRED_FLOW):
        super().__init__()
        self.flow_key = flow_key
        self.in_keys, self.out_keys = [keys.SEGMENTATION], [keys.PRED_SEGMENTATION]
        self.flow_offset, self.distributions = flow_offset, distributions
        self.scale = torch.nn.Parameter(torch.ones(()))

    def with_latent_source(self, source):
        assert source == "future", source
        return self

    def forward(self, td):
        future = slice(T, T + N_F)
        seg = td.get(keys.SEGMENTATION)[:, future]
        td.set(keys.PRED_SEGMENTATION, 50.0 * F.one_hot(seg, CFG.data.num_classes).movedim(-1, -3).float())
        td.set(keys.PRED_DEPTH, 3.0 * self.scale * td.get(keys.DEPTH)[:, future])  # scale-invariant: 0
        flow = td.get(keys.FLOW)[:, future]
        if self.flow_offset is not None:
            flow = flow + self.flow_offset.view(1, N_F, 1, 1, 1)
        td.set(self.flow_key, flow)
        for name in ("speed", "steering"):
            x = td.get(name)
            rate = x[:, T] - x[:, T - 1]
            td.set((keys.CONTROL, name), x[:, T - 1])
            td.set((keys.CONTROL, "acceleration" if name == "speed" else "steering_rate"), rate)
        if self.distributions is not None:
            for key, value in self.distributions.items():
                td.set(key, value.expand(td.batch_size[0], -1))
        return td


def _linear_controls(td):
    time = torch.arange(td.get(keys.SPEED).shape[1], dtype=torch.float32).view(1, -1, 1)
    td.set(keys.SPEED, 2.0 + 0.5 * time.expand(td.batch_size[0], -1, -1))
    td.set(keys.STEERING, 0.1 - 0.02 * time.expand(td.batch_size[0], -1, -1))
    return td


def _oracle_loss(**oracle_kw):
    return PFPLoss(Oracle(**oracle_kw), past_frames=T, future_frames=N_F, control_horizon=N_C)


def test_pfp_loss_is_zero_for_the_true_future():
    out = _oracle_loss()(_linear_controls(random_batch(CFG, 2)))
    assert set(out.keys()) == LOSS_KEYS and out.batch_size == torch.Size([])
    for name, value in out.items():
        assert value.shape == () and value.abs() < 1e-5, (name, value)


def test_pfp_loss_flow_discount_and_weights():
    offset = 0.1 * torch.arange(1, N_F + 1, dtype=torch.float32)  # inside Huber's quadratic zone
    out = _oracle_loss(flow_offset=offset)(_linear_controls(random_batch(CFG, 2)))
    # lambda_fp * lambda_f * sum_i 0.6^i * 0.5 * offset_i^2
    expected = 1.0 * 0.5 * sum(0.6**i * 0.5 * offset[i] ** 2 for i in range(N_F))
    torch.testing.assert_close(out["loss_flow"], expected)


def test_pfp_loss_kl_closed_form():
    distributions = {keys.FUTURE_LOC: torch.tensor([[0.0, 1.0]]), keys.FUTURE_SCALE: torch.tensor([[1.0, 2.0]]),
                     keys.PRESENT_LOC: torch.zeros(1, 2), keys.PRESENT_SCALE: torch.ones(1, 2)}
    out = _oracle_loss(distributions=distributions)(_linear_controls(random_batch(CFG, 2)))
    torch.testing.assert_close(out["loss_kl"], torch.tensor(0.005 * (math.log(0.5) + 2.0)))
    only_future = {k: v for k, v in distributions.items() if k[0] == "future"}
    with pytest.raises(ValueError, match="only some distribution entries"):
        _oracle_loss(distributions=only_future)(_linear_controls(random_batch(CFG, 2)))


def test_pfp_loss_set_keys_remaps_and_rejects_unknown():
    loss = _oracle_loss(flow_key=("prediction", "motion"), flow_offset=torch.full((N_F,), 0.1))
    td = _linear_controls(random_batch(CFG, 2))
    with pytest.raises(ValueError, match=r"model's output has no entry \('prediction', 'flow'\).*set_keys\(pred_flow="):
        loss(td)
    loss.set_keys(pred_flow=("prediction", "motion"))
    assert loss.tensor_keys.pred_flow == ("prediction", "motion")
    assert loss(td)["loss_flow"] > 0
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(depth_map="x")


def test_pfp_loss_bad_inputs():
    loss = _oracle_loss()
    with pytest.raises(ValueError, match="'pixels' holds 6 frames; this loss needs at least 7"):
        loss(random_batch(CFG, 2, frames=T + N_F - 1))
    td = random_batch(CFG, 2)
    td.set(keys.PIXELS, td.get(keys.PIXELS).float())
    td.get(keys.PIXELS)[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="'pixels' holds 1 NaN or infinite values"):
        loss(td)
    td = random_batch(CFG, 2)
    td.get(keys.DEPTH)[1, -1, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match=r"\('labels', 'depth'\) holds 1 NaN"):
        loss(td)
    with pytest.raises(ValueError, match="time is a batch dim"):
        loss(random_batch(CFG, 2).auto_batch_size_(batch_dims=2))
    with pytest.raises(TypeError, match="with_latent_source"):
        PFPLoss(TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["y"]),
                past_frames=T, future_frames=N_F, control_horizon=N_C)
    with pytest.raises(ValueError, match="control_horizon must be in"):
        PFPLoss(Oracle(), past_frames=T, future_frames=N_F, control_horizon=N_F + 2)
    with pytest.raises(ValueError, match="gamma_future must be in"):
        PFPLoss(Oracle(), past_frames=T, future_frames=N_F, control_horizon=N_C, gamma_future=0.0)


# --- PFPLoss on the real model ---------------------------------------------------------------


def _every_command_batch():
    td = random_batch(CFG, CFG.data.num_commands, seed=1)
    td.get(keys.COMMAND)[:] = torch.arange(CFG.data.num_commands)[:, None]  # every control branch used
    return td


def test_pfp_loss_full_model_gradients_reach_every_parameter():
    torch.manual_seed(0)
    model = build_model(CFG)
    loss_fn = PFPLoss.from_config(model, CFG)
    assert loss_fn.model.latent_source == "future" and loss_fn.future_frames == N_F
    batch = _every_command_batch()
    before = set(batch.keys(include_nested=True))
    out = loss_fn(batch)
    assert set(out.keys()) == LOSS_KEYS and all(torch.isfinite(v) for v in out.values())
    assert out["loss_kl"] > 0
    sum(out.values()).backward()
    assert set(batch.keys(include_nested=True)) == before  # the input is not written to
    params = dict(model.named_parameters())
    assert len(params) > 50 and len(list(loss_fn.parameters())) == len(params)  # shared, not copied
    for name, p in params.items():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_pfp_loss_full_model_samples_the_latent():
    torch.manual_seed(0)
    loss_fn = PFPLoss.from_config(build_model(CFG), CFG)
    batch = random_batch(CFG, 2)
    first, second = loss_fn(batch), loss_fn(batch)
    assert first["loss_segmentation"] != second["loss_segmentation"]


def test_pfp_loss_full_model_unbatched_and_deterministic():
    torch.manual_seed(0)
    out = PFPLoss.from_config(build_model(CFG), CFG)(random_batch(CFG, ()))
    assert all(v.shape == () and torch.isfinite(v) for v in out.values())
    det = CFG.replace(distribution={"probabilistic": False})
    out = PFPLoss.from_config(build_model(det), det)(random_batch(det, 2))
    assert out["loss_kl"] == 0 and all(torch.isfinite(v) for v in out.values())


def test_pfp_loss_full_model_output_checks():
    model = build_model(CFG)
    loss_fn = PFPLoss(model, past_frames=T, future_frames=N_F - 1, control_horizon=N_C)
    with pytest.raises(ValueError, match=r"wrote \('prediction', 'segmentation'\) of shape \(2, 4, 6, 32, 32\)"):
        loss_fn(random_batch(CFG, 2))
    td = random_batch(CFG, 2)
    td.get(keys.SEGMENTATION)[0, -1, 0, 0] = CFG.data.num_classes
    with pytest.raises(ValueError, match="model predicts 6; expected labels in"):
        PFPLoss.from_config(model, CFG)(td)


# --- ConditionalImitationLoss with an arbitrary actor ----------------------------------------


class SpeedHistoryMLP(torch.nn.Module):
    """Four control outputs [B, 1] from the past T speeds."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(T, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))

    def forward(self, speed):
        return self.net(speed[:, :T].flatten(1)).split(1, dim=-1)


def _actor(out_keys=CONTROL_KEYS):
    return TensorDictModule(SpeedHistoryMLP(), in_keys=[keys.SPEED], out_keys=out_keys)


def test_conditional_imitation_trains_any_actor():
    torch.manual_seed(0)
    batch = random_batch(CFG, 8)
    loss_fn = ConditionalImitationLoss(_actor(), present_index=T - 1, control_horizon=N_C)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-2)
    losses = []
    for _ in range(10):
        loss = loss_fn(batch)["loss_control"]
        optim.zero_grad()
        loss.backward()
        assert all(torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in loss_fn.parameters())
        optim.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0], losses


def test_conditional_imitation_hand_value_and_set_keys():
    class Constant(torch.nn.Module):  # v_hat = 1, vdot = 0.5, theta_hat = 0.1, thetadot = -0.1
        def forward(self, speed):
            ones = torch.ones(speed.shape[0], 1)
            return ones, 0.5 * ones, 0.1 * ones, -0.1 * ones

    out_keys = ["my_speed", "my_accel", "my_steer", "my_steer_rate"]
    loss_fn = ConditionalImitationLoss(TensorDictModule(Constant(), in_keys=["speed"], out_keys=out_keys),
                                       present_index=1, control_horizon=2, lambda_control=2.0)
    batch = TensorDict(speed=torch.tensor([[[9.0], [1.2], [1.0]]]), steering=torch.tensor([[[9.0], [0.0], [0.1]]]),
                       batch_size=[1])
    with pytest.raises(ValueError, match=r"actor's output has no entry \('control', 'speed'\)"):
        loss_fn(batch)
    loss_fn.set_keys(control_speed="my_speed", control_acceleration="my_accel", control_steering="my_steer",
                     control_steering_rate="my_steer_rate")
    # frames 1, 2 as in test_control_loss_two_steps, times lambda_c = 2
    torch.testing.assert_close(loss_fn(batch)["loss_control"], torch.tensor(2.0 * (0.05 + 0.7 * 0.26)))
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(throttle="x")


def test_conditional_imitation_bad_inputs():
    loss_fn = ConditionalImitationLoss(_actor(), present_index=T - 1, control_horizon=N_C)
    with pytest.raises(ValueError, match="'speed' holds 4 frames; this loss needs at least 5"):
        loss_fn(random_batch(CFG, 2, frames=T + N_C - 2))
    td = random_batch(CFG, 2)
    td.get(keys.STEERING)[0, T, 0] = float("nan")
    with pytest.raises(ValueError, match="'steering' holds 1 NaN"):
        loss_fn(td)
    with pytest.raises(ValueError, match=r"no entry 'steering'"):
        loss_fn(random_batch(CFG, 2).exclude(keys.STEERING))


@pytest.mark.parametrize("detach", [False, True])
def test_control_gradient_reaches_the_dynamics_only_when_not_detached(detach):
    cfg = PFPConfig.preset("debug").replace(control={"detach_dynamics": detach})
    model = build_model(cfg)
    terms = PFPLoss.from_config(model, cfg)(random_batch(cfg, 2))
    dynamics = list(model.parts["dynamics"].parameters())
    grads = torch.autograd.grad(terms["loss_control"], dynamics + list(model.parts["control"].parameters()),
                                allow_unused=True)
    on_dynamics = sum(float(g.abs().sum()) for g in grads[: len(dynamics)] if g is not None)
    on_head = sum(float(g.abs().sum()) for g in grads[len(dynamics):] if g is not None)
    assert on_head > 0
    assert (on_dynamics == 0) == detach
