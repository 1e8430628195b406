"""The paper's control loss alone as a TorchRL ``LossModule``, for any actor on batches of expert transitions
(conditional imitation: the actor outputs the branch of the expert's command)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from pfp_rl import keys
from pfp_rl.objectives.batch_checks import check_scales, check_weights, control_term, require, time_window

if TYPE_CHECKING:
    from pfp_rl.config.pfp_config import PFPConfig


class ConditionalImitationLoss(LossModule):
    """The paper's control loss alone, for any actor on batches from an expert replay buffer.

    ``loss_control = lambda_control * mean_batch sum_{i<N_c} gamma^i [(v_{t+i} - (v_hat + i vdot_hat))^2
    + (theta_{t+i} - (theta_hat + i thetadot_hat))^2]`` with ``t = present_index``: the actor writes
    the four control outputs from whatever it reads; the targets are the expert's ``"speed"`` and
    ``"steering"`` at frames ``present_index .. present_index + control_horizon - 1``. For command-
    conditioned imitation (Codevilla et al.) the actor outputs the branch of the expert's command.

    Args:
        actor: any TensorDict module writing the ``control_*`` entries of ``tensor_keys``.
        present_index: index t of the present frame in the sequence (``config.data.present_index``).
        control_horizon: N_c, frames of the control loss.
        gamma_control: discount gamma_c in (0, 1].
        lambda_control: weight lambda_c >= 0.
        speed_scale, steering_scale: units of the errors (m/s, rad), see
            :func:`pfp_rl.objectives.terms.control_loss`; 1 = the paper's raw loss.

    Shapes:
        input batch ``[*]``: ``"speed"``, ``"steering"`` [*, S, 1] with S >= present_index + N_c;
        actor outputs [*, 1] -> TensorDict with the scalar ``loss_control``, batch ``[]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> class Head(torch.nn.Module):
        ...     def forward(self, speed):
        ...         v = speed[:, -1]
        ...         return v, torch.zeros_like(v), torch.zeros_like(v), torch.zeros_like(v)
        >>> actor = TensorDictModule(Head(), in_keys=["speed"], out_keys=[
        ...     ("control", "speed"), ("control", "acceleration"), ("control", "steering"), ("control", "steering_rate")])
        >>> loss_fn = ConditionalImitationLoss(actor, present_index=0, control_horizon=2)
        >>> batch = TensorDict(speed=torch.ones(4, 3, 1), steering=torch.zeros(4, 3, 1), batch_size=[4])
        >>> loss_fn(batch)["loss_control"]
        tensor(0.)
    """

    @dataclass
    class _AcceptedKeys:
        """Targets read from the batch and outputs written by the actor; remap with ``set_keys``."""

        speed: NestedKey = keys.SPEED
        steering: NestedKey = keys.STEERING
        control_speed: NestedKey = keys.CONTROL_SPEED
        control_acceleration: NestedKey = keys.CONTROL_ACCELERATION
        control_steering: NestedKey = keys.CONTROL_STEERING
        control_steering_rate: NestedKey = keys.CONTROL_STEERING_RATE

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        present_index: int,
        control_horizon: int,
        gamma_control: float = 0.7,
        lambda_control: float = 1.0,
        speed_scale: float = 1.0,
        steering_scale: float = 1.0,
    ) -> None:
        super().__init__()
        check_scales(speed_scale=speed_scale, steering_scale=steering_scale)
        self.speed_scale, self.steering_scale = speed_scale, steering_scale
        require(present_index >= 0, f"present_index must be >= 0, got {present_index}.")
        require(control_horizon >= 1, f"control_horizon must be >= 1, got {control_horizon}.")
        check_weights(fractions=dict(gamma_control=gamma_control), weights=dict(lambda_control=lambda_control))
        self.actor = actor
        self.present_index, self.control_horizon = present_index, control_horizon
        self.gamma_control, self.lambda_control = gamma_control, lambda_control

    @classmethod
    def from_config(cls, actor: TensorDictModuleBase, config: PFPConfig, **overrides) -> ConditionalImitationLoss:
        """The loss with the present index and control horizon of ``config.data``, the discount and weight of
        ``config.loss`` and the control units of ``config.control``; ``overrides`` replace any of them."""
        settings = dict(present_index=config.data.present_index, control_horizon=config.data.control_horizon,
                        gamma_control=config.loss.gamma_control, lambda_control=config.loss.lambda_control,
                        speed_scale=config.control.speed_scale, steering_scale=config.control.steering_scale)
        return cls(actor, **{**settings, **overrides})

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tk, td = self.tensor_keys, tensordict.copy()
        window = dict(start=self.present_index, length=self.control_horizon, step_ndim=1)
        speed = time_window(td, tk.speed, "speed", **window)
        steering = time_window(td, tk.steering, "steering", **window)
        td = self.actor(td)
        loss = control_term(self, td, speed=speed, steering=steering, gamma=self.gamma_control,
                             speed_scale=self.speed_scale, steering_scale=self.steering_scale)
        return TensorDict(loss_control=self.lambda_control * loss, batch_size=[])


__all__ = ["ConditionalImitationLoss"]
