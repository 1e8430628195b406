"""What both policies share: the last T frames across steps, restarted where torchrl's ``"is_init"`` is set.

At an episode's first step the history is the first frame repeated, as the perception encoder's motion
branch treats the first frame. The env needs an ``InitTracker`` transform (:func:`with_init_tracker`).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from pfp_rl import keys
from pfp_rl.models.pfp_model import PFPModel


def with_init_tracker(env: EnvBase) -> EnvBase:
    """``env`` with an ``InitTracker`` (adds ``"is_init"``) unless it already writes one."""
    if keys.IS_INIT in env.observation_spec.keys():
        return env
    return TransformedEnv(env, InitTracker())


class FrameHistory:
    """The last ``frames`` images of each env in a batch, restarted where ``is_init`` is set.

    Shapes:
        update(pixels [*, 3, H, W], is_init [*, 1] | [*] | None) -> [*, frames, 3, H, W]
    """

    def __init__(self, frames: int) -> None:
        self.frames = frames
        self.buffer: torch.Tensor | None = None

    def reset(self) -> None:
        self.buffer = None

    def update(self, pixels: torch.Tensor, is_init: torch.Tensor | None) -> torch.Tensor:
        fresh = pixels.unsqueeze(-4).expand(*pixels.shape[:-3], self.frames, *pixels.shape[-3:])
        if self.buffer is None or self.buffer.shape != fresh.shape or self.buffer.device != pixels.device:
            self.buffer = fresh.clone()
            return self.buffer
        rolled = torch.cat([self.buffer[..., 1:, :, :, :], pixels.unsqueeze(-4)], dim=-4)
        if is_init is not None:
            init = is_init.reshape(pixels.shape[:-3]).bool()[..., None, None, None, None]
            rolled = torch.where(init, fresh, rolled)
        self.buffer = rolled
        return rolled


class HistoryPolicy(TensorDictModuleBase):
    """The base of the policies: the model in eval mode, its frame history, and the checks of what a step reads."""

    def __init__(self, model: PFPModel) -> None:
        super().__init__()
        if not isinstance(model, PFPModel):
            raise TypeError(f"Expected a PFPModel (pfp_rl.models.build_model / checkpoint.load_model), got {type(model).__name__}.")
        self.model = model.eval()
        self.io = model.io
        self.history = FrameHistory(model.io.data.past_frames)

    def reset(self) -> None:
        """Forget the frame history (the next call starts a new episode)."""
        self.history.reset()

    def _context(self, tensordict: TensorDictBase) -> torch.Tensor:
        h, w = self.io.data.image_size
        if keys.PIXELS not in tensordict.keys():
            raise ValueError(f"{type(self).__name__} reads 'pixels' [*, 3, {h}, {w}]; the input holds "
                             f"{sorted(map(str, tensordict.keys()))}.")
        pixels = tensordict.get(keys.PIXELS)
        if tuple(pixels.shape[-3:]) != (3, h, w):
            raise ValueError(f"{type(self).__name__} needs 'pixels' [*, 3, {h}, {w}] (the model's image size); got "
                             f"{tuple(pixels.shape)}. Make the env with image_size={(h, w)}.")
        if self.io.data.past_frames > 1 and keys.IS_INIT not in tensordict.keys():
            raise ValueError(
                f"{type(self).__name__} keeps a history of {self.io.data.past_frames} frames and needs "
                "'is_init' to know when an episode starts: wrap the env with "
                "pfp_rl.policies.with_init_tracker(env) (torchrl's InitTracker)."
            )
        is_init = tensordict.get(keys.IS_INIT) if keys.IS_INIT in tensordict.keys() else None
        device = next(self.model.parameters()).device  # the env may live elsewhere (CPU simulator)
        return self.history.update(pixels.to(device), None if is_init is None else is_init.to(device))


__all__ = ["FrameHistory", "HistoryPolicy", "with_init_tracker"]
