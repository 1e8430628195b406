"""The one place where TensorDict keys are attached to the network: :func:`build_model`.

The assembled :class:`PFPModel` is a ``TensorDictSequential``::

    pixels ─► perception ─► features ─► dynamics ─► dynamics ─┬─► present (loc, scale)
                                                             ├─► future  (loc, scale)   [source "future"]
                                                             │        │
                                        latent ◄─ sampler ◄──┴────────┘   (or injected, or 0)
    (dynamics[t], latent, action?) ─► future predictor ─► future_features ─► decoders ─► prediction
    (dynamics[t], command[t])      ─► control head     ─► control

Where the latent comes from is chosen explicitly, never through ``self.training``:
``"future"`` (training: sample from F, which sees the observed future), ``"present"`` (inference:
sample from P) or ``"none"`` (the deterministic model: u = 0). ``set_interaction_type`` picks a
random sample (default) or the mean. A ``"latent"`` already in the input is respected, so a caller
can fix the future.
"""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.modules import IndependentNormal

from pfp_rl import keys
from pfp_rl.config import TEMPORAL_BLOCK_ABLATIONS, PFPConfig
from pfp_rl.models.control import ControlHead
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.distributions import FutureDistribution, PresentDistribution
from pfp_rl.models.dynamics import Dynamics
from pfp_rl.models.flow_estimator import FlowEstimator
from pfp_rl.models.future import FuturePredictor
from pfp_rl.models.layers import Freezable
from pfp_rl.models.perception import PerceptionEncoder, SingleFrameHeads
from pfp_rl.models.present_path import PresentAnchoredDecoders
from pfp_rl.models.rigid_flow import RigidFlowHead

LatentSource = Literal["future", "present", "none"]
LATENT_SOURCES: tuple[str, ...] = ("future", "present", "none")


class FutureRollout(nn.Module):
    """Runs G from the present dynamics feature for N_f steps.

    Shapes:
        dynamics [*, S, C_d, h, w], latent [*, L], action [*, S, A] (only if action-conditioned)
        -> future features [*, N_f, C_d, h, w]; the action of future step i is the one taken at
        frame t + i - 1.
    """

    def __init__(self, predictor: FuturePredictor, *, present_index: int, future_frames: int) -> None:
        super().__init__()
        self.predictor = predictor
        self.present_index = present_index
        self.future_frames = future_frames

    def forward(self, dynamics: torch.Tensor, latent: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        t = self.present_index
        actions = None
        if action is not None:
            actions = action[..., t : t + self.future_frames, :]
            if actions.shape[-2] < self.future_frames:
                raise ValueError(
                    f"An action-conditioned rollout of {self.future_frames} steps needs actions for frames "
                    f"{t}..{t + self.future_frames - 1}; got 'action' of shape {tuple(action.shape)}."
                )
        return self.predictor.rollout(latent, dynamics[..., t, :, :, :], steps=self.future_frames, actions=actions)


class PresentControl(nn.Module):
    """The control head on z_t with the present frame's command.

    With ``detach_dynamics`` the head reads z_t without a gradient path back into the dynamics and
    perception (``config.control.detach_dynamics``).

    Shapes:
        dynamics [*, S, C_d, h, w], command [*, S'] (S' > present_index) or [*] -> 4 tensors [*, 1]
    """

    def __init__(self, head: ControlHead, *, present_index: int, detach_dynamics: bool = False) -> None:
        super().__init__()
        self.head = head
        self.present_index = present_index
        self.detach_dynamics = detach_dynamics

    def forward(self, dynamics: torch.Tensor, command: torch.Tensor) -> tuple[torch.Tensor, ...]:
        lead = dynamics.shape[:-4]
        if command.ndim == len(lead) + 1:  # one command per frame (any number of frames): the present's
            command = command[..., self.present_index]
        z = dynamics[..., self.present_index, :, :, :]
        out = self.head(z.detach() if self.detach_dynamics else z, command)
        return tuple(out[..., i : i + 1] for i in range(out.shape[-1]))


class _Optional(TensorDictModuleBase):
    """Runs the wrapped module only when ``active``: views of one model share the weights."""

    def __init__(self, module: TensorDictModule, *, active: bool) -> None:
        super().__init__()
        self.module = module
        self.active = active
        self.in_keys = module.in_keys
        self.out_keys = module.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(tensordict) if self.active else tensordict


class LatentSampler(TensorDictModuleBase):
    """Writes ``"latent"`` [*, L]: respects an injected one, else draws it from ``source``.

    ``"none"`` always writes zeros (the deterministic model ignores any injected latent).
    """

    def __init__(self, source: LatentSource, *, latent_dim: int) -> None:
        super().__init__()
        if source not in LATENT_SOURCES:
            raise ValueError(f"Unknown latent source {source!r}; expected one of {LATENT_SOURCES}.")
        self.source = source
        self.latent_dim = latent_dim
        self.in_keys = [] if source == "none" else [(source, "loc"), (source, "scale")]
        self.out_keys = [keys.LATENT]
        self.sampler = None
        if source != "none":
            self.sampler = ProbabilisticTensorDictModule(
                in_keys={"loc": (source, "loc"), "scale": (source, "scale")},
                out_keys=[keys.LATENT],
                distribution_class=IndependentNormal,
                default_interaction_type=InteractionType.RANDOM,
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(keys.DYNAMICS).shape[:-4]
        if self.sampler is None:
            zeros = torch.zeros(*lead, self.latent_dim, device=tensordict.device or tensordict.get(keys.DYNAMICS).device)
            return tensordict.set(keys.LATENT, zeros)
        if keys.LATENT in tensordict.keys():
            latent = tensordict.get(keys.LATENT)
            if latent.shape != (*lead, self.latent_dim):
                raise ValueError(
                    f"Injected 'latent' must have shape {(*lead, self.latent_dim)}, got {tuple(latent.shape)}."
                )
            return tensordict
        missing = [k for k in self.in_keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise ValueError(f"Latent source {self.source!r} needs {missing}, which the model did not compute.")
        return self.sampler(tensordict)


class PFPModel(TensorDictSequential):
    """The assembled network. Build it with :func:`build_model`.

    Attributes:
        config: the :class:`~pfp_rl.config.PFPConfig` it was built from.
        latent_source: where the latent comes from in this view.
        parts: the plain ``nn.Module`` of each part, by name.
    """

    def __init__(self, config: PFPConfig, parts: dict[str, nn.Module], latent_source: LatentSource) -> None:
        if not config.distribution.probabilistic:
            latent_source = "none"
        elif latent_source not in LATENT_SOURCES:
            raise ValueError(f"Unknown latent source {latent_source!r}; expected one of {LATENT_SOURCES}.")
        stages = _stages(config, parts, latent_source)
        super().__init__(*stages)
        self.config = config
        self.latent_source = latent_source
        self._parts = dict(parts)

    @property
    def parts(self) -> dict[str, nn.Module]:
        return dict(self._parts)

    @property
    def probabilistic(self) -> bool:
        return self.config.distribution.probabilistic

    @property
    def present_path(self) -> PresentAnchoredDecoders | None:
        """The decoding stage anchored on the present frame (``config.decoder.present_path``), or None."""
        return next((m.module for m in self.module if isinstance(getattr(m, "module", None), PresentAnchoredDecoders)),
                    None)

    def pretrained_parts(self) -> dict[str, nn.Module]:
        """What perception pre-training trains and then freezes, by name: the semantic branch and, with a
        present path, its heads (and with ``decoder.present_flow`` the flow estimator)."""
        parts = {"semantic branch": self._parts["perception"].semantic}
        for name, key in (("present heads", "present_heads"), ("flow estimator", "present_flow")):
            if key in self._parts:
                parts[name] = self._parts[key]
        return parts

    def freeze_perception(self) -> None:
        """Freeze the :meth:`pretrained_parts`."""
        self._parts["perception"].freeze_semantic()
        for part in self.pretrained_parts().values():
            if isinstance(part, Freezable):
                part.freeze()

    @property
    def perception_frozen(self) -> bool:
        """Whether :meth:`freeze_perception` was called (after pre-training, or by loading such a checkpoint)."""
        return self._parts["perception"].semantic_frozen

    def with_latent_source(self, source: LatentSource) -> PFPModel:
        """A view of this model, sharing every weight, that draws the latent from ``source``.

        A deterministic model (``config.distribution.probabilistic=False``) always uses ``"none"``.
        """
        return PFPModel(self.config, self._parts, source)

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        check_model_input(tensordict, self.config, needs_future=self.latent_source == "future")
        return super().forward(tensordict, *args, **kwargs)

    def sample_futures(self, tensordict: TensorDictBase, num_samples: int, *,
                       latent: torch.Tensor | None = None) -> TensorDictBase:
        """``num_samples`` futures of one context in one batched call.

        Perception, dynamics and the distributions run once on the context; the latent sampler, the
        future predictor, the decoders and the control head then run once on all ``num_samples``
        draws stacked in a new leading batch dim. Same outputs as ``num_samples`` calls of the model
        with the same draws, several times faster (``benchmarks/sampled_futures.py``).

        Args:
            tensordict: the context, batch [*].
            num_samples: K, futures per context.
            latent: optional [K, *, L] latents to use instead of drawing them.

        Shapes:
            tensordict of batch [*] -> TensorDict of batch [K, *]
        """
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be a positive int, got {num_samples!r}.")
        td = self.encode_context(tensordict.exclude(keys.LATENT)).expand(num_samples, *tensordict.batch_size)
        if latent is not None:
            expected = (num_samples, *tensordict.batch_size, self.config.distribution.latent_dim)
            if tuple(latent.shape) != expected:
                raise ValueError(f"sample_futures(latent=...) must have shape [K, *batch, L] = {expected}, got "
                                 f"{tuple(latent.shape)}.")
            td = td.clone(False).set(keys.LATENT, latent)
        for stage in self._stages()[1]:
            td = stage(td)
        return td

    def control_actor(self) -> TensorDictSequential:
        """Perception -> dynamics -> control head: the stages of this model that driving by imitation
        runs, sharing its weights (no distributions, no future rollout).

        Shapes:
            ``"pixels"`` [*, S >= T, 3, H, W], ``"command"`` [*, S] or [*] -> the ``("control", ...)``
            entries [*, 1]
        """
        stages = list(self.module)
        control = next(m for m in stages if keys.CONTROL_SPEED in m.out_keys)
        return TensorDictSequential(stages[0], stages[1], control)

    def _stages(self) -> tuple[list[nn.Module], list[nn.Module]]:
        """The model's stages before the latent sampler (the context) and from it on (the futures)."""
        stages = list(self.module)
        split = next(i for i, m in enumerate(stages) if isinstance(m, LatentSampler))
        return stages[:split], stages[split:]

    def encode_context(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The part of a call that does not depend on the latent: perception, dynamics, distributions.

        :meth:`sample_futures` runs it once for K futures; ``benchmarks/sampled_futures.py`` times it
        to bound what sharing it can gain.

        Shapes:
            tensordict of batch [*] -> the same with ``"features"``, ``"dynamics"`` and the
            distributions' ``loc`` / ``scale``
        """
        check_model_input(tensordict, self.config, needs_future=self.latent_source == "future")
        td = tensordict
        for stage in self._stages()[0]:
            td = stage(td)
        return td


def check_model_input(tensordict: TensorDictBase, config: PFPConfig, *, needs_future: bool) -> None:
    """Raise a ValueError that says what to pass when ``tensordict`` cannot feed the model."""
    data = config.data
    required = [keys.PIXELS, keys.COMMAND] + ([keys.ACTION] if config.future.action_conditioning else [])
    present = set(tensordict.keys(include_nested=True))
    missing = [k for k in required if k not in present]
    if missing:
        raise ValueError(
            f"The model input is missing {missing}; it holds {sorted(map(str, present))}. Pass 'pixels' "
            f"[*, S, 3, H, W], 'command' [*, S] (and 'action' [*, S, 2] when action-conditioned)."
        )
    pixels = tensordict.get(keys.PIXELS)
    h, w = data.image_size
    if pixels.ndim < 4 or tuple(pixels.shape[-3:]) != (3, h, w):
        raise ValueError(
            f"'pixels' must be [*, S, 3, {h}, {w}] for this config, got {tuple(pixels.shape)}. Collect data "
            f"at image size {h}x{w} or build the model with a matching data.image_size."
        )
    needed = data.sequence_length if needs_future else data.past_frames
    if pixels.shape[-4] < needed:
        raise ValueError(
            f"'pixels' holds {pixels.shape[-4]} frames but this model needs at least {needed} "
            f"({'T + N_f' if needs_future else 'T'} = {needed}: past_frames={data.past_frames}, "
            f"future_frames={data.future_frames}); sample longer sequences."
        )


def _stages(config: PFPConfig, parts: dict[str, nn.Module], source: LatentSource) -> list[TensorDictModuleBase]:
    data = config.data
    stages: list[TensorDictModuleBase] = [
        TensorDictModule(parts["perception"], in_keys=[keys.PIXELS], out_keys=[keys.FEATURES]),
        TensorDictModule(parts["dynamics"], in_keys=[keys.FEATURES], out_keys=[keys.DYNAMICS]),
    ]
    if config.distribution.probabilistic:
        stages.append(
            _Optional(
                TensorDictModule(parts["present"], in_keys=[keys.DYNAMICS],
                                 out_keys=[keys.PRESENT_LOC, keys.PRESENT_SCALE]),
                active=True,
            )
        )
        stages.append(
            _Optional(
                TensorDictModule(parts["future"], in_keys=[keys.DYNAMICS], out_keys=[keys.FUTURE_LOC, keys.FUTURE_SCALE]),
                active=source == "future",
            )
        )
    stages.append(LatentSampler(source, latent_dim=config.distribution.latent_dim))
    rollout_keys = [keys.DYNAMICS, keys.LATENT] + ([keys.ACTION] if config.future.action_conditioning else [])
    decoders, decoder_keys = parts["decoders"], [keys.FUTURE_FEATURES]
    dec = config.decoder
    if dec.present_path != "none":
        decoders = PresentAnchoredDecoders(
            parts["decoders"], parts["present_heads"], parts["perception"], present_index=data.present_index,
            warp=dec.present_path == "warp", present_stage=dec.present_stage,
            pinned_class=None if dec.pinned_class < 0 else dec.pinned_class, rigid_flow=parts.get("rigid_flow"),
            present_flow=parts.get("present_flow"))
        decoder_keys = [keys.FUTURE_FEATURES, keys.PIXELS]
    stages += [
        TensorDictModule(
            FutureRollout(parts["predictor"], present_index=data.present_index, future_frames=data.future_frames),
            in_keys=rollout_keys,
            out_keys=[keys.FUTURE_FEATURES],
        ),
        TensorDictModule(decoders, in_keys=decoder_keys,
                         out_keys=[keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW]),
        TensorDictModule(
            PresentControl(parts["control"], present_index=data.present_index,
                           detach_dynamics=config.control.detach_dynamics),
            in_keys=[keys.DYNAMICS, keys.COMMAND],
            out_keys=[keys.CONTROL_SPEED, keys.CONTROL_ACCELERATION, keys.CONTROL_STEERING,
                      keys.CONTROL_STEERING_RATE],
        ),
    ]
    return stages


def build_parts(config: PFPConfig) -> dict[str, nn.Module]:
    """The plain ``nn.Module`` of every part, built from the config."""
    data, dist = config.data, config.distribution
    perception = PerceptionEncoder(
        stage_channels=config.perception.stage_channels,
        blocks_per_stage=config.perception.blocks_per_stage,
        out_channels=config.perception.out_channels,
        motion=config.perception.motion,
        motion_channels=config.perception.motion_channels,
    )
    dyn = config.dynamics
    dynamics = Dynamics(
        config.perception.out_channels, dyn.channels, model=dyn.model, kernel=tuple(dyn.kernel),
        residual_convs=dyn.residual_convs, **TEMPORAL_BLOCK_ABLATIONS[dyn.ablation],
    )
    c_d = dyn.out_channels
    parts: dict[str, nn.Module] = {"perception": perception, "dynamics": dynamics}
    if dist.probabilistic:
        head = dict(latent_dim=dist.latent_dim, channels=dist.channels, min_scale=dist.min_scale)
        parts["present"] = PresentDistribution(c_d, present_index=data.present_index, **head)
        parts["future"] = FutureDistribution(c_d, present_index=data.present_index, offsets=data.future_offsets,
                                             **head)
    parts["predictor"] = FuturePredictor(
        c_d, latent_dim=dist.latent_dim, layers=config.future.layers, residual_convs=config.future.residual_convs,
        action_dim=config.future.action_dim if config.future.action_conditioning else 0,
    )
    dec = config.decoder
    parts["decoders"] = FutureDecoders(c_d, num_classes=data.num_classes, channels=tuple(dec.channels),
                                       output_size=tuple(data.image_size))
    if dec.present_path != "none":
        parts["present_heads"] = SingleFrameHeads(perception.features_channels(dec.present_stage),
                                                  num_classes=data.num_classes,
                                                  channels=tuple(dec.channels), output_size=tuple(data.image_size))
        PresentAnchoredDecoders.zero_corrections(parts["decoders"], warp=dec.present_path == "warp")
        if dec.rigid_flow:
            parts["rigid_flow"] = RigidFlowHead(c_d, output_size=tuple(data.image_size))
        if dec.present_flow:
            parts["present_flow"] = FlowEstimator()
    ctl = config.control
    parts["control"] = ControlHead(c_d, num_commands=data.num_commands, conv_channels=ctl.conv_channels,
                                   trunk=ctl.trunk, branch=ctl.branch, pool_size=ctl.pool_size,
                                   speed_offset=ctl.speed_offset,
                                   speed_scale=ctl.speed_scale, steering_scale=ctl.steering_scale)
    return parts


def build_model(config: PFPConfig | str, *, latent_source: LatentSource = "present") -> PFPModel:
    """Build the network of ``config`` (a :class:`PFPConfig` or a preset name).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = build_model("debug").eval()
        >>> td = TensorDict({"pixels": torch.zeros(2, 3, 3, 32, 32, dtype=torch.uint8),
        ...                  "command": torch.zeros(2, 3, dtype=torch.long)}, batch_size=[2])
        >>> model(td)["prediction", "segmentation"].shape
        torch.Size([2, 4, 6, 32, 32])
    """
    if isinstance(config, str):
        config = PFPConfig.preset(config)
    return PFPModel(config, build_parts(config), latent_source)


def parameter_counts(model: PFPModel) -> dict[str, int]:
    """Trainable parameters of each part, by name."""
    return {name: sum(p.numel() for p in part.parameters()) for name, part in model.parts.items()}
