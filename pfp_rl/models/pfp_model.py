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

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from pfp_rl import keys
from pfp_rl.config.parts import TEMPORAL_BLOCK_ABLATIONS, DataConfig
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.envs.labels import BLOCKING_CLASSES, VEHICLE
from pfp_rl.models.control import ControlHead
from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.distributions import FutureDistribution, PresentDistribution
from pfp_rl.models.dynamics import Dynamics
from pfp_rl.models.ego_motion import EgoControlEnsemble
from pfp_rl.models.flow_estimator import FlowEstimator
from pfp_rl.models.future import FuturePredictor
from pfp_rl.models.layers import Freezable
from pfp_rl.models.odometry_flow import OdometryFlow
from pfp_rl.models.perception import PerceptionEncoder, SingleFrameHeads
from pfp_rl.models.present_path import PresentAnchoredDecoders
from pfp_rl.models.ray_depth import RayCastDepth
from pfp_rl.models.rigid_flow import RigidFlowHead
from pfp_rl.models.vehicle_motion import VehicleMotion
from pfp_rl.models.stages import (
    LATENT_SOURCES,
    EgoControlForecast,
    FutureRollout,
    LatentSampler,
    LatentSource,
    OptionalStage,
    PresentControl,
)


@dataclass(frozen=True)
class ModelIO:
    """What the users of a built model need to know of it, read off its config in one place.

    Attributes:
        name: the config's name (a preset, or ``"custom"``).
        data: the frames, image size, classes, commands and frame rate it reads and predicts.
        temporal_model: the dynamics module (``"temporal_block"``, ...).
        probabilistic: whether it has present/future distributions (else the latent is 0).
        latent_dim: L, the latent's size.
        action_conditioned: whether the future predictor reads the action.
        action_dim: the action's size (read only when action-conditioned).
        hidden_shape: ``(layers, C_d, h, w)`` of the future predictor's state for one rollout.
        odometry: whether the decoders read the present ``speed`` and ``steering`` (``decoder.odometry``).
        ego_forecast: whether the model forecasts the ego's future controls and moves the view along them
            (``decoder.odometry_controls="predicted"``; it then also reads ``command`` for them).
    """

    name: str
    data: DataConfig
    temporal_model: str
    probabilistic: bool
    latent_dim: int
    action_conditioned: bool
    action_dim: int
    hidden_shape: tuple[int, int, int, int]
    odometry: bool = False
    ego_forecast: bool = False

    @classmethod
    def of(cls, config: PFPConfig) -> ModelIO:
        fh, fw = config.feature_size
        return cls(name=config.name, data=config.data, temporal_model=config.dynamics.model,
                   probabilistic=config.distribution.probabilistic, latent_dim=config.distribution.latent_dim,
                   action_conditioned=config.future.action_conditioning, action_dim=config.future.action_dim,
                   hidden_shape=(config.future.layers, config.dynamics.out_channels, fh, fw),
                   odometry=config.decoder.odometry,
                   ego_forecast=config.decoder.forecasts_ego_controls)


class PFPModel(TensorDictSequential):
    """The assembled network. Build it with :func:`build_model`.

    Attributes:
        config: the :class:`~pfp_rl.config.PFPConfig` it was built from (to save, copy or rebuild it;
            what it reads and predicts is :attr:`io`).
        io: the :class:`ModelIO`: what it reads and predicts.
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
        self.io = ModelIO.of(config)
        self.latent_source = latent_source
        self._parts = dict(parts)

    @property
    def parts(self) -> dict[str, nn.Module]:
        return dict(self._parts)

    @property
    def probabilistic(self) -> bool:
        return self.io.probabilistic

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

    def rebuilt(self, config: PFPConfig, *, fresh: tuple[str, ...]) -> PFPModel:
        """A new model of ``config`` (this one's changed), in eval mode: the parts named in ``fresh`` newly
        initialised, every other part's weights, and the perception's freezing, copied from this one."""
        new = build_model(config, latent_source=self.latent_source)
        for name, part in self._parts.items():
            if name not in fresh:
                new._parts[name].load_state_dict(part.state_dict())
        if self.perception_frozen:
            new.freeze_perception()
        return new.eval()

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

    def latent_encoder(self) -> TensorDictSequential:
        """Perception -> dynamics -> present distribution -> latent: what an imagined rollout starts from,
        sharing this model's weights (the latent from P, or 0 for a deterministic model).

        Shapes:
            ``"pixels"`` [*, T, 3, H, W] -> ``"dynamics"`` [*, T, C_d, h, w], ``"latent"`` [*, L]
        """
        context, futures = self.with_latent_source("present")._stages()
        return TensorDictSequential(*context, futures[0])

    def ego_control_forecast(self) -> TensorDictModule | None:
        """The stage that forecasts the ego's controls over the future frames (``decoder.odometry_controls=
        "predicted"``), sharing this model's weights, or None.

        Shapes:
            ``"dynamics"`` [*, S, C_d, h, w], ``"command"`` [*, S] or [*], ``"speed"``, ``"steering"`` [*, S, 1]
            -> ``("ego_forecast", "speed" | "steering")`` [*, N_f, 1]
        """
        return next((m for m in self.module if keys.EGO_SPEED in getattr(m, "out_keys", ())), None)

    @property
    def future_predictor(self) -> FuturePredictor:
        """The ConvGRU future predictor (``"predictor"`` part): state from the present, one step per frame."""
        return self._parts["predictor"]

    @property
    def decoders(self) -> nn.Module:
        """The decoding stage: :attr:`present_path` when the future is anchored on the present frame, else
        the plain :class:`~pfp_rl.models.decoders.FutureDecoders`."""
        return self.present_path or self._parts["decoders"]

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
    required = [keys.PIXELS, keys.COMMAND] + ([keys.ACTION] if config.future.action_conditioning else []) \
        + ([keys.SPEED, keys.STEERING] if config.decoder.odometry else []) \
        + ([keys.SPEED] if config.control.speed_input and not config.decoder.odometry else [])
    present = set(tensordict.keys(include_nested=True))
    missing = [k for k in required if k not in present]
    if missing:
        raise ValueError(
            f"The model input is missing {missing}; it holds {sorted(map(str, present))}. Pass 'pixels' "
            f"[*, S, 3, H, W], 'command' [*, S] (and 'action' [*, S, 2] when action-conditioned, 'speed' and "
            f"'steering' [*, S, 1] when decoder.odometry=True, 'speed' when control.speed_input=True)."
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
            OptionalStage(
                TensorDictModule(parts["present"], in_keys=[keys.DYNAMICS],
                                 out_keys=[keys.PRESENT_LOC, keys.PRESENT_SCALE]),
                active=True,
            )
        )
        stages.append(
            OptionalStage(
                TensorDictModule(parts["future"], in_keys=[keys.DYNAMICS], out_keys=[keys.FUTURE_LOC, keys.FUTURE_SCALE]),
                active=source == "future",
            )
        )
    stages.append(LatentSampler(source, latent_dim=config.distribution.latent_dim))
    if "ego_controls" in parts:  # after the sampler: an imagined rollout's context (latent_encoder) needs no controls
        stages.append(TensorDictModule(EgoControlForecast(parts["ego_controls"], present_index=data.present_index,
                                                          top_speed=config.decoder.forecast_top_speed,
                                                          gain=config.decoder.forecast_gain,
                                                          speed_gain=config.decoder.forecast_speed_gain,
                                                          stopped_speed=config.decoder.forecast_stopped_speed),
                                       in_keys=[keys.DYNAMICS, keys.COMMAND, keys.SPEED, keys.STEERING],
                                       out_keys=[keys.EGO_SPEED, keys.EGO_STEERING]))
    rollout_keys = [keys.DYNAMICS, keys.LATENT] + ([keys.ACTION] if config.future.action_conditioning else [])
    decoders, decoder_keys = parts["decoders"], [keys.FUTURE_FEATURES]
    dec = config.decoder
    if dec.present_path != "none":
        # the depth label's ray cast (no weights), shared by the present depth and the future frames' cast, and
        # built only when one of them reads it
        rays = (RayCastDepth(data.image_size, data.metres_per_pixel or 1.0, BLOCKING_CLASSES)
                if dec.present_depth == "rays" or dec.depth_cast_weight > 0 else None)
        decoders = PresentAnchoredDecoders(
            parts["decoders"], parts["present_heads"], parts["perception"], present_index=data.present_index,
            warp=dec.present_path == "warp", present_stage=dec.present_stage,
            pinned_class=None if dec.pinned_class < 0 else dec.pinned_class, rigid_flow=parts.get("rigid_flow"),
            present_flow=parts.get("present_flow"), odometry=parts.get("odometry"),
            odometry_frame=data.present_index - dec.odometry_lag, detach_warp=dec.detach_warp,
            pin_segmentation=dec.pin_segmentation, pin_footprint=dec.pin_footprint, pin_argmax=dec.pin_argmax,
            warp_depth=dec.warp_depth, ray_depth=rays if dec.present_depth == "rays" else None,
            depth_cast=rays if dec.depth_cast_weight > 0 else None, depth_cast_weight=dec.depth_cast_weight,
            learned_flow=dec.learned_flow,
            vehicle_motion=VehicleMotion.for_view(VEHICLE, top_speed=dec.vehicle_top_speed, frame_rate=data.frame_rate,
                                                  metres_per_pixel=data.metres_per_pixel or 1.0)
            if dec.vehicle_motion else None)
        decoder_keys = [keys.FUTURE_FEATURES, keys.PIXELS] + ([keys.SPEED, keys.STEERING] if dec.odometry else []) \
            + ([keys.EGO_SPEED, keys.EGO_STEERING] if "ego_controls" in parts else [])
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
            in_keys=[keys.DYNAMICS, keys.COMMAND] + ([keys.SPEED] if config.control.speed_input else []),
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
        if dec.odometry:
            parts["odometry"] = OdometryFlow(output_size=tuple(data.image_size), trainable=not dec.freeze_odometry)
        if dec.forecasts_ego_controls:
            ctl = config.control
            parts["ego_controls"] = EgoControlEnsemble(
                c_d, members=dec.forecast_members, future_frames=data.future_frames, num_commands=data.num_commands,
                speed_scale=ctl.speed_scale, steering_scale=ctl.steering_scale)
    ctl = config.control
    parts["control"] = ControlHead(c_d, num_commands=data.num_commands, conv_channels=ctl.conv_channels,
                                   trunk=ctl.trunk, branch=ctl.branch, pool_size=ctl.pool_size,
                                   speed_offset=ctl.speed_offset, speed_scale=ctl.speed_scale,
                                   steering_scale=ctl.steering_scale, speed_input=ctl.speed_input)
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


__all__ = ["ModelIO", "PFPModel", "build_model", "build_parts", "check_model_input", "parameter_counts"]
