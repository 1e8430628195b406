"""PFPWorldModelEnv: the torchrl env contract, batch dims, latents, action conditioning, planners, rewards."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner, MPPIPlanner, ValueOperator
from torchrl.objectives.value import TDLambdaEstimator

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.envs.bev import EGO, OFF_ROAD, ROAD, VEHICLE, BEVSpec
from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.envs.scene_reward import RewardWeights, SceneReward, ego_ring_mask
from pfp_rl.envs.world_model import PFPWorldModelEnv
from pfp_rl.models import build_model

CFG = PFPConfig.preset("debug").replace(future={"action_conditioning": True})
T, (H, W) = CFG.data.past_frames, CFG.data.image_size


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model(CFG).eval()


def _context(*batch: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    pixels = torch.randint(0, 256, (*batch, T, 3, H, W), generator=g, dtype=torch.uint8)
    return TensorDict({keys.PIXELS: pixels, keys.COMMAND: torch.zeros(batch, dtype=torch.long)}, batch_size=batch)


def _constant(action: torch.Tensor):
    return lambda td: td.set(keys.ACTION, action.expand(*td.batch_size, 2))


def _rollout(env, state, steps, action):
    return env.rollout(steps, policy=_constant(action), tensordict=state, auto_reset=False, break_when_any_done=False)


def test_check_env_specs(model):
    check_env_specs(PFPWorldModelEnv(model, context=_context()))


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_rollout_shapes_over_batch_dims(model, batch):
    env = PFPWorldModelEnv(model)
    steps = 3
    out = _rollout(env, env.reset(_context(*batch)), steps, torch.zeros(2))
    assert out.batch_size == (*batch, steps)
    assert out["next", keys.PRED_SEGMENTATION].shape == (*batch, steps, CFG.data.num_classes, H, W)
    assert out["next", keys.PRED_DEPTH].shape == (*batch, steps, 1, H, W)
    assert out["next", keys.PRED_FLOW].shape == (*batch, steps, 2, H, W)
    hidden = (CFG.future.layers, CFG.dynamics.out_channels, *CFG.feature_size)
    assert out["next", keys.HIDDEN].shape == (*batch, steps, *hidden)
    assert out["next", keys.REWARD].shape == (*batch, steps, 1)
    assert out["next", keys.DONE].dtype == torch.bool
    # the recurrent state really advances (ModelBasedEnvBase drops undeclared keys)
    assert not torch.equal(out[keys.HIDDEN][..., 0, :, :, :, :], out[keys.HIDDEN][..., 1, :, :, :, :])


def test_rollout_without_policy_uses_default_context(model):
    env = PFPWorldModelEnv(model, context=_context())
    assert env.rollout(2, break_when_any_done=False).batch_size == (2,)


def test_k_copies_of_one_context_are_k_futures_with_a_fixed_latent(model):
    env = PFPWorldModelEnv(model)
    k = 4
    out = _rollout(env, env.reset(_context().expand(k)), 3, torch.zeros(2))
    latent = out[keys.LATENT]
    assert not torch.allclose(latent[0], latent[1])
    assert torch.equal(out["next", keys.LATENT], latent) and torch.equal(latent[:, :1].expand_as(latent), latent)
    seg = out["next", keys.PRED_SEGMENTATION]
    assert not torch.allclose(seg[0], seg[1])


def test_same_latent_gives_the_same_rollout(model):
    env = PFPWorldModelEnv(model)
    context = _context(2)
    context[keys.LATENT] = torch.randn(2, CFG.distribution.latent_dim)
    actions = torch.tensor([0.3, -0.5])
    a = _rollout(env, env.reset(context), 3, actions)
    b = _rollout(env, env.reset(context), 3, actions)
    torch.testing.assert_close(a["next", keys.PRED_SEGMENTATION], b["next", keys.PRED_SEGMENTATION])
    with set_interaction_type(InteractionType.DETERMINISTIC):  # the present mean
        m1, m2 = env.reset(_context()), env.reset(_context())
    torch.testing.assert_close(m1[keys.LATENT], m2[keys.LATENT])


def test_opposite_steering_gives_different_futures(model):
    env = PFPWorldModelEnv(model)
    context = _context()
    context[keys.LATENT] = torch.zeros(CFG.distribution.latent_dim)
    left = _rollout(env, env.reset(context), 3, torch.tensor([0.0, -1.0]))
    right = _rollout(env, env.reset(context), 3, torch.tensor([0.0, 1.0]))
    assert not torch.allclose(left["next", keys.PRED_SEGMENTATION], right["next", keys.PRED_SEGMENTATION])


def test_without_action_conditioning_the_action_is_ignored():
    env = PFPWorldModelEnv(build_model("debug").eval())
    context = _context()
    context[keys.LATENT] = torch.zeros(PFPConfig.preset("debug").distribution.latent_dim)
    a = _rollout(env, env.reset(context), 2, torch.tensor([0.0, -1.0]))
    b = _rollout(env, env.reset(context), 2, torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(a["next", keys.PRED_SEGMENTATION], b["next", keys.PRED_SEGMENTATION])


def test_deterministic_model_has_a_zero_latent():
    cfg = CFG.replace(distribution={"probabilistic": False})
    env = PFPWorldModelEnv(build_model(cfg).eval())
    state = env.reset(_context(2))
    assert torch.equal(state[keys.LATENT], torch.zeros(2, cfg.distribution.latent_dim))


def test_rollout_extends_a_replay_buffer(model):
    env = PFPWorldModelEnv(model)
    out = _rollout(env, env.reset(_context(2)), 3, torch.zeros(2))
    buffer = ReplayBuffer(storage=LazyTensorStorage(16))
    buffer.extend(out.reshape(-1))
    assert len(buffer) == 6
    assert buffer.sample(4)["next", keys.PRED_SEGMENTATION].shape == (4, CFG.data.num_classes, H, W)


def _planners(env):
    value = ValueOperator(lambda latent: latent.new_zeros(*latent.shape[:-1], 1), in_keys=[keys.LATENT])
    advantage = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=value)
    common = dict(planning_horizon=3, optim_steps=2, num_candidates=8, top_k=3)
    return {"cem": CEMPlanner(env, **common), "mppi": MPPIPlanner(env, advantage, temperature=1.0, **common)}


@pytest.mark.parametrize("name", ["cem", "mppi"])
def test_planners_return_actions_in_the_action_spec(model, name):
    env = PFPWorldModelEnv(model, outputs=("segmentation", "flow"))
    planner = _planners(env)[name]
    with torch.no_grad():
        out = planner(env.reset(_context()))
    action = out[keys.ACTION]
    assert action.shape == env.action_spec.shape == (2,)
    assert env.action_spec.is_in(action)
    assert bool((action.abs() <= 1).all())


def test_context_errors_say_what_to_pass(model):
    env = PFPWorldModelEnv(model)
    with pytest.raises(ValueError, match="needs a context"):
        env.reset()
    with pytest.raises(ValueError, match="needs 'pixels'"):
        env.reset(TensorDict({keys.COMMAND: torch.zeros((), dtype=torch.long)}))
    with pytest.raises(ValueError, match=r"must be \[\*batch, T, 3, 32, 32\]"):
        env.reset(TensorDict({keys.PIXELS: torch.zeros(T, 3, 16, 16, dtype=torch.uint8)}))
    with pytest.raises(ValueError, match="T >= past_frames = 3"):
        env.reset(TensorDict({keys.PIXELS: torch.zeros(1, 3, H, W, dtype=torch.uint8)}))
    with pytest.raises(ValueError, match="holding 'pixels'"):
        env.reset({"frames": torch.zeros(T, 3, H, W)})
    with pytest.raises(ValueError, match="subset of"):
        PFPWorldModelEnv(model, outputs=("segmentation", "optical_flow"))


def test_a_longer_context_uses_its_last_frames(model):
    env = PFPWorldModelEnv(model)
    context = _context()
    longer = torch.cat([torch.zeros(2, 3, H, W, dtype=torch.uint8), context[keys.PIXELS]])
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a = env.reset(context)
        b = env.reset({keys.PIXELS: longer})
    torch.testing.assert_close(a[keys.HIDDEN], b[keys.HIDDEN])


def test_scene_reward_on_hand_made_scenes():
    spec = BEVSpec(image_size=(32, 32), metres_per_pixel=1.0)
    ring = ego_ring_mask(spec)
    reward = SceneReward(ring, metres_per_pixel=0.5,
                         weights=RewardWeights(progress=1.0, collision=10.0, off_road=2.0, collision_threshold=0.5))
    sure = lambda cls: torch.nn.functional.one_hot(torch.full((32, 32), cls), 6).permute(2, 0, 1).float() * 50  # noqa: E731
    flow = torch.zeros(2, 32, 32)
    flow[1] = 4.0  # the static world moves 4 px down: the ego advanced 4 px = 2 m
    r, done, collision, off_road, progress = reward(sure(ROAD), flow)
    assert collision.item() == pytest.approx(0.0, abs=1e-6) and off_road.item() == pytest.approx(0.0, abs=1e-6)
    assert progress.item() == pytest.approx(2.0) and r.item() == pytest.approx(2.0, abs=1e-4) and not done.item()
    r, done, collision, _, _ = reward(sure(VEHICLE), flow)
    # a crash: -10 of collision risk and the crash penalty, 100 by default
    assert collision.item() == pytest.approx(1.0) and done.item() and r.item() == pytest.approx(-110.0, abs=1e-4)
    _, _, _, off_road, progress = reward(sure(OFF_ROAD))
    assert off_road.item() == pytest.approx(1.0) and progress.item() == 0.0
    # a vehicle in the ring's pixels only, the ego elsewhere: full risk; the ego alone: none
    logits = sure(EGO)
    assert reward(logits)[2].item() == pytest.approx(0.0, abs=1e-6)
    logits[:, ring] = sure(VEHICLE)[:, ring]
    assert reward(logits)[2].item() == pytest.approx(1.0)


def test_a_crash_costs_more_than_any_near_miss_over_the_horizon():
    # planners drop the rewards after an imagined episode ends: crashing at step 1 must not beat driving
    # on for N_f steps at a risk just below the threshold
    ring = ego_ring_mask(BEVSpec(image_size=(32, 32), metres_per_pixel=1.0))
    reward = SceneReward(ring)
    risk = lambda p: torch.log(torch.tensor([1 - p, 1e-9, 1e-9, p, 1e-9, 1e-9]))[:, None, None].expand(6, 32, 32)  # noqa: E731
    crash, done, *_ = reward(risk(0.9))
    near, not_done, *_ = reward(risk(0.45))
    assert done.item() and not not_done.item()
    assert crash.item() < 10 * near.item()  # N_f = 10 steps of a near miss


def test_ego_ring_surrounds_the_ego():
    spec = BEVSpec(image_size=(32, 32), metres_per_pixel=1.0)
    ring = ego_ring_mask(spec)
    r0, c0 = spec.ego_pixel
    assert not ring[math.floor(r0), math.floor(c0)]  # the ego's own pixel is not in it
    rows, cols = ring.nonzero(as_tuple=True)
    assert rows.float().mean().item() == pytest.approx(r0, abs=0.5) and cols.float().mean().item() == pytest.approx(c0, abs=0.5)
    with pytest.raises(ValueError, match="ring is empty"):
        ego_ring_mask(BEVSpec(image_size=(32, 32), metres_per_pixel=10.0), margin=(0.1, 0.1))


def test_collision_risk_is_kept_in_the_observation(model):
    env = PFPWorldModelEnv(model)
    out = _rollout(env, env.reset(_context()), 2, torch.zeros(2))
    risk = out["next", keys.COLLISION_RISK]
    assert risk.shape == (2, 1) and bool(((risk >= 0) & (risk <= 1)).all())


def test_without_observed_predictions_the_rewards_are_the_same(model):
    full = PFPWorldModelEnv(model, outputs=("segmentation", "flow"))
    lean = PFPWorldModelEnv(model, outputs=("segmentation", "flow"), observe_predictions=False, context=_context())
    check_env_specs(lean)
    context = _context(2)
    context[keys.LATENT] = torch.randn(2, CFG.distribution.latent_dim)
    action = torch.tensor([0.5, -0.2])
    a = _rollout(full, full.reset(context.clone()), 3, action)  # torchrl's reset updates its input
    b = _rollout(lean, lean.reset(context.clone()), 3, action)
    assert keys.PREDICTION in a["next"].keys() and keys.PREDICTION not in b["next"].keys()
    assert keys.PREDICTION not in b.keys()
    torch.testing.assert_close(a["next", keys.REWARD], b["next", keys.REWARD])
    torch.testing.assert_close(a["next", keys.HIDDEN], b["next", keys.HIDDEN])
    torch.testing.assert_close(a["next", keys.COLLISION_RISK], b["next", keys.COLLISION_RISK])


def test_nan_actions_are_refused_naming_the_entry(model):
    # issue 14: a NaN action used to pass through to a NaN reward with done False
    env = PFPWorldModelEnv(model)
    state = env.reset(_context(2))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(state.clone().set(keys.ACTION, torch.tensor([[0.0, float("nan")], [0.0, 0.0]])))


def test_actions_outside_the_range_are_clipped_like_the_real_env(model):
    env = PFPWorldModelEnv(model)
    state = env.reset(_context(2))
    wild = env.step(state.clone().set(keys.ACTION, torch.tensor([[3.0, -7.0], [0.5, 0.5]])))
    clipped = env.step(state.clone().set(keys.ACTION, torch.tensor([[1.0, -1.0], [0.5, 0.5]])))
    torch.testing.assert_close(wild[keys.NEXT, keys.HIDDEN], clipped[keys.NEXT, keys.HIDDEN])


def test_an_action_of_the_wrong_shape_says_which_shape(model):
    # issue 14: one action of shape [2] for a batch of 2 rollouts gave an unclear RuntimeError
    env = PFPWorldModelEnv(model)
    state = env.reset(_context(2))
    with pytest.raises(ValueError, match=r"\[\*batch, 2\] = \[2, 2\].*got \[2\]"):
        env.step(state.clone().set(keys.ACTION, torch.zeros(2)))


@pytest.mark.parametrize("change, match", [(dict(collision=-1.0), "must be >= 0"),
                                           (dict(collision_threshold=1.5), "collision_threshold")])
def test_bad_reward_weights_are_refused_naming_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        RewardWeights(**change)


def test_an_odometry_world_model_reads_the_present_speed_and_steering():
    config = CFG.replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, -0.04], [0.0, -0.7], [0.3, 0.0]]))
    env = PFPWorldModelEnv(model)
    context = _context(2)
    with pytest.raises(ValueError, match=r"needs 'speed' \[\*batch, T, 1\] = \(2, 3, 1\)"):
        env.reset(context)
    context.update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1)})
    state = env.reset(context)
    flow = state[keys.ANCHOR_OBSERVED_FLOW]
    assert flow[:, 1].mean().item() == pytest.approx(0.3 * 8.0, rel=1e-5) and flow[:, 0].abs().max().item() < 1e-6
    assert _rollout(env, state, 3, torch.zeros(2)).shape == (2, 3)
    single = _context().update({keys.SPEED: torch.full((T, 1), 8.0), keys.STEERING: torch.zeros(T, 1)})
    check_env_specs(PFPWorldModelEnv(model, context=single))


def _odometry_model():
    """Not action-conditioned; its odometry map moves the view 0.3 px down per m/s of speed, nothing else."""
    config = CFG.replace(future={"action_conditioning": False}, decoder={"present_path": "warp", "odometry": True})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.3, 0.0]]))
    return model


def test_action_driven_odometry_moves_the_view_as_the_action_moves_the_ego():
    env = PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(frame_rate=5, ticks=3))
    assert env.action_conditioned  # through the odometry, though the future predictor reads no action
    context = _context(2).update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1)})
    state = env.reset(context)
    assert state[keys.ANCHOR_OBSERVED_FLOW].abs().max().item() == 0.0  # each step adds its own odometry
    assert state[keys.ANCHOR_SPEED].tolist() == [[8.0], [8.0]]
    out = _rollout(env, state, 3, torch.tensor([1.0, 0.0]))  # full throttle: +5 m/s^2, +1 m/s per frame
    assert out["next", keys.ANCHOR_SPEED][0, :, 0].tolist() == pytest.approx([9.0, 10.0, 11.0])
    # the zero-initialised flow head adds nothing: the flow is the odometry of the frame's mean speed
    recorded = torch.tensor([8.0, 9.0, 10.0]) + 4 / 6
    flow = out["next", keys.PRED_FLOW][0]
    assert flow[:, 1].mean((-1, -2)).tolist() == pytest.approx((0.3 * recorded).tolist(), rel=1e-5)
    assert flow[:, 0].abs().max().item() < 1e-6
    braking = _rollout(env, env.reset(context), 3, torch.tensor([-1.0, 0.0]))
    assert braking["next", keys.PRED_FLOW][0, -1, 1].mean().item() == pytest.approx(0.3 * (6.0 - 4 / 6), rel=1e-5)
    assert not torch.allclose(braking["next", keys.PRED_SEGMENTATION], out["next", keys.PRED_SEGMENTATION])
    single = _context().update({keys.SPEED: torch.full((T, 1), 8.0), keys.STEERING: torch.zeros(T, 1)})
    check_env_specs(PFPWorldModelEnv(_odometry_model(), context=single, kinematics=EgoKinematics()))


def test_a_forecasting_world_model_moves_the_view_along_its_forecast_as_the_model_does():
    config = CFG.replace(future={"action_conditioning": False}, decoder={
        "present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": "predicted"})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, 0.5], [0.0, 0.0], [0.3, 0.0]]))
    n_f = config.data.future_frames
    with torch.no_grad():  # the forecast speeds up by 1 m/s per frame and steers a little
        head = model.parts["ego_controls"].members[0]
        head.residual.bias.copy_(torch.stack([torch.arange(1.0, n_f + 1) / head.scales[0],
                                              torch.full((n_f,), 0.05) / head.scales[1]], -1).flatten())
    env = PFPWorldModelEnv(model)
    context = _context(2).update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1)})
    with pytest.raises(ValueError, match="forecasts the ego's controls from its command"):
        env.reset(context.exclude(keys.COMMAND))
    with set_interaction_type(InteractionType.DETERMINISTIC):
        state = env.reset(context)
        out = _rollout(env, state, n_f + 2, torch.zeros(2))
        own = model(context.clone())
    assert state[keys.ANCHOR_EGO_FLOWS].shape == (2, n_f, 2, H, W)
    assert out["next", keys.ANCHOR_STEP][0, :, 0].tolist() == list(range(1, n_f + 3))
    imagined = out["next", keys.PRED_FLOW]
    assert torch.allclose(imagined[:, :n_f], own.get(keys.PRED_FLOW), atol=1e-5)
    assert not torch.allclose(imagined[:, :n_f], imagined[:, :1].expand_as(imagined[:, :n_f]))  # each its own
    assert torch.allclose(imagined[:, n_f:], imagined[:, n_f - 1 : n_f].expand(-1, 2, -1, -1, -1), atol=1e-5)
    single = _context().update({keys.SPEED: torch.full((T, 1), 8.0), keys.STEERING: torch.zeros(T, 1)})
    check_env_specs(PFPWorldModelEnv(model, context=single))


def test_action_driven_odometry_needs_a_model_with_odometry(model):
    with pytest.raises(ValueError, match="decoder.present_path and decoder.odometry must be True"):
        PFPWorldModelEnv(model, kinematics=EgoKinematics())


def test_residual_actions_start_at_the_prior_and_pay_for_leaving_it():
    env = PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(frame_rate=5, ticks=3), residual_actions=True,
                           residual_cost=2.0)
    context = _context(2).update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1)})
    with pytest.raises(ValueError, match=r"needs 'prior_action' \[\*batch, 2\] = \(2, 2\)"):
        env.reset(context)
    context.set(keys.PRIOR_ACTION, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))  # full throttle
    at_prior = _rollout(env, env.reset(context), 3, torch.zeros(2))
    assert at_prior["next", keys.ANCHOR_SPEED][0, :, 0].tolist() == pytest.approx([9.0, 10.0, 11.0])
    assert at_prior["next", keys.PRIOR_ACTION].eq(torch.tensor([1.0, 0.0])).all()  # carried along the rollout
    absolute = PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(frame_rate=5, ticks=3))
    reference = _rollout(absolute, absolute.reset(context.exclude(keys.PRIOR_ACTION)), 3, torch.tensor([0.0, 0.0]))
    braking = _rollout(env, env.reset(context), 3, torch.tensor([-1.0, 0.0]))  # 1 + (-1): the throttle released
    assert braking["next", keys.ANCHOR_SPEED][0, :, 0].tolist() == pytest.approx([8.0, 8.0, 8.0])
    assert braking["next", keys.REWARD].flatten().tolist() == pytest.approx(
        (reference["next", keys.REWARD] - 2.0).flatten().tolist(), abs=1e-5)  # 2.0 * |(-1, 0)|^2 per step
    per_dimension = PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(frame_rate=5, ticks=3),
                                     residual_actions=True, residual_cost=(2.0, 8.0))
    swerving = _rollout(per_dimension, per_dimension.reset(context), 3, torch.tensor([-1.0, 0.5]))
    steered = _rollout(absolute, absolute.reset(context.exclude(keys.PRIOR_ACTION)), 3, torch.tensor([0.0, 0.5]))
    assert swerving["next", keys.REWARD].flatten().tolist() == pytest.approx(
        (steered["next", keys.REWARD] - (2.0 + 8.0 * 0.25)).flatten().tolist(), abs=1e-5)
    for bad in (-1.0, (1.0, 2.0, 3.0)):
        with pytest.raises(ValueError, match="residual_cost must be one weight >= 0 or one per action dimension"):
            PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(), residual_actions=True, residual_cost=bad)
    single = _context().update({keys.SPEED: torch.full((T, 1), 8.0), keys.STEERING: torch.zeros(T, 1),
                                keys.PRIOR_ACTION: torch.tensor([0.5, -0.2])})
    check_env_specs(PFPWorldModelEnv(_odometry_model(), context=single, kinematics=EgoKinematics(), residual_actions=True))


def test_plan_return_scores_fixed_plans_as_the_env_steps_them():
    env = PFPWorldModelEnv(_odometry_model(), kinematics=EgoKinematics(frame_rate=5, ticks=3), residual_actions=True)
    context = _context(2).update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1),
                                  keys.PRIOR_ACTION: torch.zeros(2, 2)})
    state = env.reset(context)
    before = state.clone()
    plans = torch.tensor([[[0.0, 0.0]] * 3, [[0.5, -0.3]] * 3])  # [2, H = 3, 2]
    scored = env.plan_return(state, plans)
    stepped = torch.stack([_rollout(env, env.reset(context[i:i + 1]), 3, plans[i, 0])["next", keys.REWARD][0].sum(0)
                           for i in range(2)])
    assert scored.shape == (2, 1) and torch.allclose(scored, stepped, atol=1e-5)
    assert (state == before).all()  # the state it started from is left as it was


def test_imagined_cars_move_as_the_model_moves_them():
    config = CFG.replace(future={"action_conditioning": False}, decoder={
        "present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": "predicted",
        "vehicle_motion": True})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, 0.5], [0.0, 0.0], [0.3, 0.0]]))
    still = build_model(config.replace(decoder={"vehicle_motion": False})).eval()
    still.load_state_dict(model.state_dict())
    t, n_f = config.data.present_index, config.data.future_frames

    def present(pixels, frame=None):  # road, and a car that moved 2 px right from frame t-1 to t
        logits = torch.zeros(*pixels.shape[:-4], config.data.num_classes, H, W)
        logits[..., 1, :, :] = 5.0
        start = 4 if frame is None or frame == t else 2
        logits[..., 3, 10, start : start + 3] = 10.0
        return logits, torch.zeros(*pixels.shape[:-4], 1, H, W)

    for path in (model.present_path, still.present_path):
        path.present = present
    context = _context(2).update({keys.SPEED: torch.full((2, T, 1), 8.0), keys.STEERING: torch.zeros(2, T, 1)})
    with set_interaction_type(InteractionType.DETERMINISTIC):
        state = PFPWorldModelEnv(model).reset(context.clone())
        out = _rollout(PFPWorldModelEnv(model), state, n_f, torch.zeros(2))
        own, unmoved = model(context.clone()), still(context.clone())
    assert state[keys.ANCHOR_VEHICLES][:, 0, 10, 4:7].eq(1).all() and state[keys.ANCHOR_VEHICLES].sum() == 6
    assert (state[keys.ANCHOR_VEHICLE_VELOCITY][:, 0].abs().sum(-1) > 1).all()  # the car moves, on the scene too
    segmentation = own.get(keys.PRED_SEGMENTATION)
    assert not torch.equal(segmentation.argmax(-3), unmoved.get(keys.PRED_SEGMENTATION).argmax(-3))
    torch.testing.assert_close(out["next", keys.PRED_SEGMENTATION], segmentation, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["next", keys.PRED_FLOW], own.get(keys.PRED_FLOW), atol=1e-4, rtol=1e-4)
    with set_interaction_type(InteractionType.DETERMINISTIC):  # the planner's way: the cars move with the scene
        with_scene = PFPWorldModelEnv(model, vehicle_motion=False)
        scene_state = with_scene.reset(context.clone())
        scene_out = _rollout(with_scene, scene_state, n_f, torch.zeros(2))
    assert keys.ANCHOR_VEHICLES not in scene_state.keys(True)
    torch.testing.assert_close(scene_out["next", keys.PRED_SEGMENTATION], unmoved.get(keys.PRED_SEGMENTATION),
                               atol=1e-4, rtol=1e-4)
    single = _context().update({keys.SPEED: torch.full((T, 1), 8.0), keys.STEERING: torch.zeros(T, 1)})
    check_env_specs(PFPWorldModelEnv(model, context=single))
    check_env_specs(PFPWorldModelEnv(model, context=single, kinematics=EgoKinematics()))
