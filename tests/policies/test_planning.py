"""The planner's behaviour: torchrl's CEM and MPPI over PFPWorldModelEnv steer around a car that lane
keeping would hit, in a constructed imagined scene; and over a world model whose odometry the candidate
actions drive (``kinematics``), it brakes for a stopped car that keeping its speed would hit.

The scene replaces two parts of a real :class:`PFPModel` by hand-written ones, so that the imagined
future is known exactly: the future predictor integrates the steering into the ego's lateral offset
(pixels, kept in the recurrent state), and the decoders draw road everywhere with a car exactly on the
ring around the ego where it would be touched, seen shifted sideways by that offset. Lane keeping
(steering 0, what the imitation policy does on a straight lane) keeps the car in the ring at every
step: a predicted collision. Steering either way moves it out after two steps. Everything else is
the library's: the model's perception and dynamics encode the context, ``PFPWorldModelEnv`` steps
and scores (:class:`SceneReward`), and torchrl's planners search.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import step_mdp

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.envs.bev import ROAD, VEHICLE, BEVSpec
from pfp_rl.envs.ego_kinematics import EgoKinematics
from pfp_rl.envs.scene_reward import SceneReward, ego_ring_mask
from pfp_rl.envs.world_model import PFPWorldModelEnv
from pfp_rl.models import PFPModel, build_model, build_parts
from pfp_rl.policies import PlanningPolicy

CFG = PFPConfig.preset("debug").replace(future={"action_conditioning": True})
SPEC = BEVSpec(tuple(CFG.data.image_size), 1.0)
PIXELS_PER_STEERING_STEP = 2.0  # full steering moves the ego 2 px sideways per imagined step


class LateralOffset(nn.Module):
    """A future predictor whose state is the ego's lateral offset in pixels (every entry holds it)."""

    def __init__(self, layers: int) -> None:
        super().__init__()
        self.layers, self.action_dim, self.latent_dim = layers, 2, CFG.distribution.latent_dim

    def initial_state(self, z: torch.Tensor) -> torch.Tensor:
        return z.new_zeros(*z.shape[:-3], self.layers, *z.shape[-3:])

    def step(self, latent, state, action=None):
        state = state + PIXELS_PER_STEERING_STEP * action[..., 1].reshape(*action.shape[:-1], 1, 1, 1, 1)
        return state[..., -1, :, :, :], state


class CarOnTheRing(nn.Module):
    """Decoders: road everywhere, and a car on the ego's ring shifted sideways by minus the ego's offset."""

    HEADS = ("segmentation", "depth", "flow")

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("ring", ego_ring_mask(SPEC))

    def decode(self, g: torch.Tensor, heads, *, positive_depth: bool = True):
        lead = g.shape[:-3]
        offset = g[..., 0, 0, 0].round().long().reshape(-1)  # [N] pixels
        h, w = SPEC.image_size
        source = torch.arange(w) + offset[:, None]  # [N, W]: the car moves opposite to the ego
        car = self.ring[:, source.clamp(0, w - 1)].permute(1, 0, 2) & ((source >= 0) & (source < w))[:, None, :]
        logits = torch.full((offset.numel(), CFG.data.num_classes, h, w), -10.0)
        logits[:, ROAD] = 0.0
        logits[:, VEHICLE] = torch.where(car, 20.0, -10.0)
        out = {"segmentation": logits, "depth": torch.ones(offset.numel(), 1, h, w),
               "flow": torch.zeros(offset.numel(), 2, h, w)}
        return tuple(out[name].reshape(*lead, *out[name].shape[1:]) for name in heads)


def _scene_model() -> PFPModel:
    torch.manual_seed(0)
    parts = build_parts(CFG)
    parts["predictor"], parts["decoders"] = LateralOffset(CFG.future.layers), CarOnTheRing()
    return PFPModel(CFG, parts, "present").eval()


def _imagined_return(model: PFPModel, steering: float, steps: int = 5) -> float:
    world = PFPWorldModelEnv(model, reward=SceneReward.from_bev_spec(SPEC), outputs=("segmentation", "flow"))
    state = world.reset(TensorDict({keys.PIXELS: torch.zeros(1, CFG.data.past_frames, 3, *SPEC.image_size)}, [1]))
    rollout = world.rollout(steps, policy=lambda td: td.set(keys.ACTION, torch.tensor([[0.0, steering]])),
                            tensordict=state, auto_reset=False, break_when_any_done=False)
    return float(rollout[keys.NEXT, keys.REWARD].sum())


def test_lane_keeping_hits_the_car_in_the_constructed_scene():
    model = _scene_model()
    assert _imagined_return(model, 0.0) < -40  # about -10 (a full collision) at each of 5 steps
    assert _imagined_return(model, 1.0) > -25 and _imagined_return(model, -1.0) > -25  # out after two steps


@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_the_planner_steers_around_the_car(planner):
    model = _scene_model()
    torch.manual_seed(0)
    policy = PlanningPolicy(model, planner=planner, horizon=5, optim_steps=4, num_candidates=32, top_k=4,
                            reward=SceneReward.from_bev_spec(SPEC))
    td = TensorDict({keys.PIXELS: torch.zeros(3, *SPEC.image_size, dtype=torch.uint8),
                     "is_init": torch.ones(1, dtype=torch.bool)})
    steering = float(policy(td)[keys.ACTION][1])
    assert abs(steering) > 0.5, steering
    assert _imagined_return(model, steering) > _imagined_return(model, 0.0) + 20


class StoppedCarAhead(nn.Module):
    """Present heads that see road everywhere and (with ``car``) a stopped car in the ego's lane, its rear 8 m ahead."""

    def __init__(self, car: bool = True) -> None:
        super().__init__()
        forward, right = (torch.as_tensor(x, dtype=torch.float32).reshape(SPEC.image_size) for x in SPEC.ego_grid())
        self.register_buffer("car", (forward >= 8.0) & (forward <= 13.0) & (right.abs() <= 1.0) & car)

    def forward(self, features: torch.Tensor):
        n, (h, w) = features.shape[0], SPEC.image_size
        logits = torch.full((n, CFG.data.num_classes, h, w), -10.0)
        logits[:, ROAD] = 0.0
        logits[:, VEHICLE] = torch.where(self.car, 20.0, -10.0)
        return logits, torch.ones(n, 1, h, w)


def _odometry_scene_model(car: bool = True) -> PFPModel:
    """Not action-conditioned: only the odometry, as the candidate action drives it, moves the imagined view
    (1 m/px, 5 Hz: the static scene moves v / 5 px down the view per frame at v m/s)."""
    config = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "odometry": True})
    torch.manual_seed(0)
    model = build_model(config).eval()
    model.parts["odometry"].motion.weight.data.copy_(torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.2, 0.0]]))
    model.present_path.present_heads = StoppedCarAhead(car)
    return model


def _odometry_return(policy: PlanningPolicy, acceleration: float, context: TensorDict, steps: int = 5) -> float:
    world = policy.world
    state, total = world.reset(context), 0.0
    for _ in range(steps):
        state = world.step(state.set(keys.ACTION, torch.tensor([[acceleration, 0.0]])))
        total += float(state["next", keys.REWARD])
        state = step_mdp(state)
    return total


class KeepGoing(nn.Module):
    """A prior policy that keeps its speed and lane: action (0, 0), what lane keeping at cruise speed does."""

    def forward(self, tensordict):
        return tensordict.set(keys.ACTION, torch.zeros(*tensordict.batch_size, 2))


SPEED = torch.full((1,), 6.0)
OBSERVATION = TensorDict({keys.PIXELS: torch.zeros(3, *SPEC.image_size, dtype=torch.uint8),
                          "is_init": torch.ones(1, dtype=torch.bool), keys.SPEED: SPEED, keys.STEERING: torch.zeros(1)})


def _odometry_planner(planner: str, car: bool = True, **kwargs) -> PlanningPolicy:
    torch.manual_seed(0)
    return PlanningPolicy(_odometry_scene_model(car), planner=planner, horizon=5, optim_steps=5, num_candidates=64,
                          top_k=8, reward=SceneReward.from_bev_spec(SPEC), kinematics=EgoKinematics(frame_rate=5, ticks=3),
                          **kwargs)


@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_the_planner_brakes_for_a_stopped_car_through_the_action_driven_odometry(planner):
    policy = _odometry_planner(planner)
    td = OBSERVATION.clone()
    context = TensorDict({keys.PIXELS: torch.zeros(1, CFG.data.past_frames, 3, *SPEC.image_size),
                          keys.SPEED: SPEED.expand(1, CFG.data.past_frames, 1),
                          keys.STEERING: torch.zeros(1, CFG.data.past_frames, 1)}, [1])
    with torch.no_grad():
        keep_speed, brake = _odometry_return(policy, 0.0, context), _odometry_return(policy, -1.0, context)
        assert keep_speed < brake - 1.0  # at 6 m/s the car reaches the ring by the 4th frame; braking stops 3.3 m later
        acceleration = float(policy(td)[keys.ACTION][0])
        assert acceleration < -0.3, acceleration
        assert _odometry_return(policy, acceleration, context) > keep_speed + 1.0


@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_a_planner_on_a_prior_keeps_it_on_a_free_road_and_brakes_where_it_would_hit_the_car(planner):
    from tensordict.nn import TensorDictModule

    prior = TensorDictModule(KeepGoing(), in_keys=[], out_keys=[])
    prior.forward = KeepGoing().forward  # writes the action itself
    with torch.no_grad():
        options = dict(prior=prior, residual_cost=0.2, prior_margin=0.5)
        free = _odometry_planner(planner, car=False, **options)(OBSERVATION.clone())[keys.ACTION]
        blocked = _odometry_planner(planner, **options)(OBSERVATION.clone())[keys.ACTION]
    assert free.tolist() == [0.0, 0.0]  # nothing to avoid: no residual beats the prior by the margin
    assert blocked[0].item() < -0.3, blocked  # the prior would drive into the stopped car
