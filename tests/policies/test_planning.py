"""The planner's behaviour: torchrl's CEM and MPPI over PFPWorldModelEnv steer around a car that lane
keeping would hit, in a constructed imagined scene.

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

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.envs.bev import ROAD, VEHICLE, BEVSpec
from pfp_rl.envs.scene_reward import SceneReward, ego_ring_mask
from pfp_rl.envs.world_model import PFPWorldModelEnv
from pfp_rl.models import PFPModel, build_parts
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
