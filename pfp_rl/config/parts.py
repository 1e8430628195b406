"""The parts of a :class:`~pfp_rl.config.PFPConfig`: frozen dataclasses, one per part of the model, its
data, losses and training. Every field is validated in ``__post_init__`` with the offending value in
the message.

Examples:
    >>> from pfp_rl.config.parts import DataConfig
    >>> DataConfig(past_frames=3, future_frames=4).sequence_length
    7
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from pfp_rl.config.presets import PRESET_PARTS

TemporalModelName = Literal["temporal_block", "res3d", "convgru", "s3d", "static"]
TEMPORAL_MODELS: tuple[str, ...] = ("temporal_block", "res3d", "convgru", "s3d", "static")
# Appendix A.3: which 3D convolutions a Temporal Block has and whether it pools global context.
TEMPORAL_BLOCK_ABLATIONS: dict[str, dict[str, bool]] = {
    "i": dict(horizontal_motion=False, vertical_motion=False, global_context=False),
    "ii": dict(horizontal_motion=True, vertical_motion=False, global_context=False),
    "iii": dict(horizontal_motion=False, vertical_motion=True, global_context=False),
    "iv": dict(horizontal_motion=True, vertical_motion=True, global_context=False),
    "v": dict(horizontal_motion=True, vertical_motion=True, global_context=True),
}
PRESETS: tuple[str, ...] = tuple(PRESET_PARTS)


def require(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``: how every field check reports its value."""
    if not condition:
        raise ValueError(message)


def _positive_ints(name: str, values: tuple[int, ...], *, allow_empty: bool = False) -> None:
    require(
        isinstance(values, tuple) and (allow_empty or len(values) > 0)
        and all(isinstance(v, int) and v > 0 for v in values),
        f"{name} must be a {'possibly empty ' if allow_empty else 'non-empty '}tuple of positive "
        f"ints, got {values!r}.",
    )


@dataclass(frozen=True)
class DataConfig:
    """What the model expects of a sample: image size, label classes and its time needs."""

    image_size: tuple[int, int] = (64, 64)
    """(H, W) of the bird's-eye input image and of every label."""
    num_classes: int = 6
    """Segmentation classes, see ``pfp_rl.envs.bev.CLASSES``."""
    past_frames: int = 5
    """T: frames of past context including the present one (paper: 5 = 1 s at 5 Hz)."""
    future_frames: int = 10
    """N_f: future frames to predict (paper: 10 = 2 s at 5 Hz)."""
    control_horizon: int = 5
    """N_c: future steps of the linearly extrapolated control loss (not given by the paper)."""
    num_commands: int = 4
    """High-level commands, see ``pfp_rl.envs.expert.COMMANDS``."""
    frame_rate: int = 5
    """Frames per second of the data (paper: 5 Hz): what one step of the past, future and control means.
    Checked against every dataset it trains on or is tested on."""
    metres_per_pixel: float | None = None
    """Ground size of one pixel of the camera the model learns from. Training records it from its data
    (:func:`pfp_rl.data.sources.with_camera_scale`) and every dataset it is tested on must match it, as
    its flows and the odometry map are in pixels of that camera. None: not recorded (checkpoints from
    before it was, and models without the odometry map trained on several scales)."""

    def __post_init__(self) -> None:
        _positive_ints("data.image_size", tuple(self.image_size))
        require(len(self.image_size) == 2, f"data.image_size must be (H, W), got {self.image_size!r}.")
        require(self.num_classes >= 2, f"data.num_classes must be >= 2, got {self.num_classes}.")
        require(self.past_frames >= 1, f"data.past_frames must be >= 1, got {self.past_frames}.")
        require(self.future_frames >= 1, f"data.future_frames must be >= 1, got {self.future_frames}.")
        require(
            1 <= self.control_horizon <= self.future_frames + 1,
            f"data.control_horizon must be in [1, future_frames + 1 = {self.future_frames + 1}], "
            f"got {self.control_horizon}.",
        )
        require(self.num_commands >= 1, f"data.num_commands must be >= 1, got {self.num_commands}.")
        require(isinstance(self.frame_rate, int) and self.frame_rate >= 1,
               f"data.frame_rate must be a positive int (Hz), got {self.frame_rate!r}.")
        require(self.metres_per_pixel is None or (isinstance(self.metres_per_pixel, (int, float))
                                                  and 0.05 <= self.metres_per_pixel <= 10),
                f"data.metres_per_pixel must be None or a number in [0.05, 10], got {self.metres_per_pixel!r}.")

    @property
    def sequence_length(self) -> int:
        """S = T + N_f: consecutive frames of one episode in a training sample."""
        return self.past_frames + self.future_frames

    @property
    def present_index(self) -> int:
        """Index of the present frame t inside a sample: T - 1."""
        return self.past_frames - 1

    @property
    def future_offsets(self) -> tuple[int, ...]:
        """J = {nT | 0 <= n <= floor(N_f / T)} U {N_f} (paper section 3.4), relative to t."""
        t, n_f = self.past_frames, self.future_frames
        return tuple(sorted({n * t for n in range(n_f // t + 1)} | {n_f}))


@dataclass(frozen=True)
class PerceptionConfig:
    """Per-frame CNN encoder (section 3.1), a stand-in for the paper's pre-trained encoders."""

    stage_channels: tuple[int, ...] = (16, 32, 64)
    """Channels of each stage; every stage halves the resolution (features at 1 / 2**len)."""
    blocks_per_stage: int = 1
    """Residual blocks after each strided convolution."""
    out_channels: int = 64
    """C: channels of the perception features x_t."""
    motion: bool = True
    """Add a motion branch on consecutive frame pairs (stands in for PWC-Net features)."""
    motion_channels: int = 16
    """Channels of the motion branch, concatenated to the semantic features."""

    def __post_init__(self) -> None:
        _positive_ints("perception.stage_channels", self.stage_channels)
        require(self.blocks_per_stage >= 0, f"perception.blocks_per_stage must be >= 0, got {self.blocks_per_stage}.")
        require(self.out_channels > 0, f"perception.out_channels must be > 0, got {self.out_channels}.")
        require(self.motion_channels > 0, f"perception.motion_channels must be > 0, got {self.motion_channels}.")

    @property
    def downsample(self) -> int:
        return 2 ** len(self.stage_channels)


@dataclass(frozen=True)
class DynamicsConfig:
    """Temporal model Y (section 3.2, appendix A.2)."""

    model: str = "temporal_block"
    """One of ``TEMPORAL_MODELS``: the Temporal Block or a comparison model of Table 1."""
    channels: tuple[int, ...] = (80, 88, 96, 104)
    """Output channels of each temporal block (paper: 4 blocks, growing by alpha = 8)."""
    kernel: tuple[int, int, int] = (2, 3, 3)
    """(k_t, k_s, k_s) of the 3D convolutions."""
    residual_convs: int = 4
    """2D residual convolutions between consecutive temporal blocks (paper: 4)."""
    ablation: str = "v"
    """Temporal Block variant of appendix A.3, one of ``TEMPORAL_BLOCK_ABLATIONS`` ("v" = ours)."""

    def __post_init__(self) -> None:
        require(
            self.model in TEMPORAL_MODELS,
            f"Unknown temporal model {self.model!r}; expected one of {TEMPORAL_MODELS}.",
        )
        _positive_ints("dynamics.channels", self.channels)
        _positive_ints("dynamics.kernel", tuple(self.kernel))
        require(len(self.kernel) == 3, f"dynamics.kernel must be (k_t, k_s, k_s), got {self.kernel!r}.")
        require(self.residual_convs >= 0, f"dynamics.residual_convs must be >= 0, got {self.residual_convs}.")
        require(
            self.ablation in TEMPORAL_BLOCK_ABLATIONS,
            f"Unknown Temporal Block ablation {self.ablation!r}; expected one of "
            f"{tuple(TEMPORAL_BLOCK_ABLATIONS)}.",
        )
        require(
            self.ablation == "v" or self.model == "temporal_block",
            f"dynamics.ablation={self.ablation!r} applies to the Temporal Block only, got model={self.model!r}; "
            "use ablation='v' with the comparison models.",
        )

    @property
    def out_channels(self) -> int:
        """C_d: channels of the dynamics features z_t."""
        return self.channels[-1]

    @property
    def receptive_field(self) -> int | None:
        """Frames each output sees (None for the recurrent ConvGRU, which sees all the past)."""
        if self.model == "static":
            return 1
        if self.model == "convgru":
            return None
        # A residual 3D block (Hara et al.) holds two temporal convolutions.
        convs_per_block = 2 if self.model == "res3d" else 1
        return 1 + convs_per_block * len(self.channels) * (self.kernel[0] - 1)


@dataclass(frozen=True)
class DistributionConfig:
    """Present and future diagonal Gaussians (section 3.4)."""

    probabilistic: bool = True
    """False gives the deterministic model: the future predictor's input is u = 0."""
    latent_dim: int = 16
    """L (paper: 16)."""
    channels: tuple[int, ...] = (52, 52)
    """Channels of the stride-2 residual convolutions (paper: [52, 52])."""
    min_scale: float = 1e-4
    """Floor on sigma, so the KL and the entropy stay finite."""

    def __post_init__(self) -> None:
        require(self.latent_dim > 0, f"distribution.latent_dim must be > 0, got {self.latent_dim}.")
        _positive_ints("distribution.channels", self.channels)
        require(self.min_scale > 0, f"distribution.min_scale must be > 0, got {self.min_scale}.")


@dataclass(frozen=True)
class FutureConfig:
    """Future predictor G (section 3.3)."""

    layers: int = 5
    """D: repeats of [ConvGRU + residual convs] (paper: 5)."""
    residual_convs: int = 3
    """Spatial residual convolutions after each ConvGRU (paper: 3)."""
    action_conditioning: bool = False
    """Our extension for planning: concatenate each future step's action to the GRU input."""
    action_dim: int = 2
    """Size of the action, (acceleration, steering)."""

    def __post_init__(self) -> None:
        require(self.layers >= 1, f"future.layers must be >= 1, got {self.layers}.")
        require(self.residual_convs >= 0, f"future.residual_convs must be >= 0, got {self.residual_convs}.")
        require(self.action_dim >= 1, f"future.action_dim must be >= 1, got {self.action_dim}.")


PresentPath = Literal["none", "repeat", "warp"]
PRESENT_PATHS: tuple[str, ...] = ("none", "repeat", "warp")
ODOMETRY_CONTROLS: tuple[str, ...] = ("next", "last", "predicted")
PRESENT_DEPTHS: tuple[str, ...] = ("head", "rays")


@dataclass(frozen=True)
class DecoderConfig:
    """Segmentation / depth / flow decoders (appendix A.2)."""

    channels: tuple[int, int, int] = (32, 32, 16)
    """Two upsampling convolutions and one convolution (paper: 32, 32, 16)."""
    present_path: str = "none"
    """Our departure (``pfp_rl.models.present_path``): ``"none"`` decodes the future from g alone (the
    paper); ``"repeat"`` adds g's decoding to the present frame's single-frame prediction; ``"warp"``
    also moves that prediction along the predicted flow."""
    pinned_class: int = -1
    """With ``present_path="warp"``: a class that never moves in the view (the ego, 4), or -1 for none."""
    present_stage: int = -1
    """With a present path: the semantic features its heads read, -1 the branch's output (the model's
    feature resolution), k the output of perception stride-2 stage k (finer: 1/2**(k+1))."""
    present_flow: bool = False
    """With ``present_path="warp"``: the flow observed between the last two frames (a small flow network,
    ``pfp_rl.models.flow_estimator``, pre-trained on frame pairs with the perception, then frozen) is every
    future frame's flow before the decoder's correction: training starts at constant motion, not at rest."""
    rigid_flow: bool = False
    """With ``present_path="warp"``: add the ego's rigid motion (3 numbers per frame,
    ``pfp_rl.models.rigid_flow``) to the dense flow decoder's output."""
    odometry: bool = False
    """With ``present_path="warp"``: the ego's motion over the next frame, from its present speed and
    steering (``pfp_rl.models.odometry_flow``, fitted to the training data's flow labels before the first
    step), is every future frame's flow before the decoder's correction. The model then reads ``speed`` and
    ``steering`` [*, S, 1] beside the pixels. Off in the paper, which sees only images."""
    freeze_odometry: bool = False
    """With ``odometry``: the map stays as calibrated before the first step (no gradient); off, it trains
    with the rest of the model."""
    odometry_controls: str = "next"
    """With ``odometry``: which frame's speed and steering it reads. ``"last"``: those applied over the last
    frame (t-1 -> t), known at t: a forecast from what has been observed. ``"next"``: those the ego applies
    over the coming frame (t -> t+1, a dataset's frame t): its own decision at t, which a driving stack
    knows once it has decided but an observer does not, so that model is conditioned on the ego's next
    control (on the tuning windows the ``"next"`` model shipped on 2026-12-18 wins +8.4% over Repeat frame
    with them and +2.0% when it is given the last ones instead; docs/LEARNING.md). ``"predicted"``: at each future
    step those the ego will apply then, forecast from what is known at t (z_t, the command, the last applied
    controls) by :class:`~pfp_rl.models.ego_motion.EgoControlPredictor`, starting at the last ones and trained on
    the data's future controls (``loss.lambda_ego_controls``). Trained by the one-hour recipe on the junctions it
    won 5.3 points there and lost 1.7 on the racetrack, 33 on the highway and 147 on merge, whose speeds it never
    saw, unless held to the training data's speeds (``forecast_top_speed``; docs/LEARNING.md, "The ego's own
    future"). The ``cpu`` preset trains ``"last"``; the shipped model is ``"predicted"``, its forecast fitted after
    the world model by ``pfp-rl fit-forecast`` (:mod:`pfp_rl.training.forecast_fit`: five members, gated by the
    familiarity of z_t; docs/LEARNING.md, "A forecast fitted after the world model")."""
    forecast_top_speed: float | None = None
    """With ``odometry_controls="predicted"``: the speed (m/s) up to which the forecast's residuals on the last
    controls apply in full; they fade out linearly to none at 1.5 times it, where the forecast reads the last
    controls. The junctions the forecast learns from never go faster than 10 m/s; on the highway's 20-24 m/s it
    turned the view (docs/LEARNING.md, "The ego's own future"). None: no limit. No weights."""
    forecast_gain: float = 1.0
    """With ``odometry_controls="predicted"``: the share in [0, 1] of the forecast's residuals on the last controls
    that the odometry reads (times ``forecast_top_speed``'s fade): 1, the forecast as trained; 0, the last
    controls. A shrinkage toward what is known: on the racetrack, never trained on, the full forecast's steering
    is further from the truth than the last controls' (docs/LEARNING.md, "The ego's own future": at 0.25 the
    model of 2026-12-22 is above the shipped weights on the junction and both racetrack tuning sets). No
    weights."""
    forecast_speed_gain: float = 1.0
    """With ``odometry_controls="predicted"``: the share in [0, 1] of the speed forecast's residuals that the
    odometry reads, on top of ``forecast_gain`` (the steering's stay at ``forecast_gain``). 0 moves the view at the
    last speed along the forecast's steering: on held-out junction windows the speed forecast gains far less over
    the last speed than the steering forecast over the last steering (docs/LEARNING.md, "The speed forecast"). No
    weights."""
    forecast_stopped_speed: float | None = None
    """With ``odometry_controls="predicted"``: the last speed (m/s) at and below which the speed forecast's residuals
    do not apply, so that a stopped ego is forecast to stay as slow as it is; they fade in linearly to full at twice
    it. The training windows hold almost no waits, and on held-out junction windows that start stopped the speed
    forecast's error is above the last speed's, and between 1 and 3 m/s too (docs/LEARNING.md, "A stopped ego stays
    stopped", "A slow ego stays slow": the shipped model has 1.5). None: no floor. No weights."""
    forecast_members: int = 1
    """With ``odometry_controls="predicted"``: how many :class:`~pfp_rl.models.ego_motion.EgoControlPredictor` s the
    forecast averages (:class:`~pfp_rl.models.ego_motion.EgoControlEnsemble`; ``pfp-rl fit-forecast`` fits each on
    its own bootstrap of the windows). On the shipped weights' tuning windows 5 members gave +28.9% at the junctions
    against one member's +27.2% (docs/LEARNING.md, "A forecast fitted after the world model")."""
    detach_warp: bool = False
    """With ``present_path="warp"``: the segmentation and depth losses do not train the flow the present is
    moved along (it learns from the flow labels alone); off, their top-k gradients through the warp shape it."""
    pin_segmentation: bool = False
    """With ``pinned_class``: its logit is the present frame's at every horizon, not warped and not corrected,
    so the warp leaves no trail of the ego on the pixels that sample from inside its footprint."""
    pin_footprint: bool = False
    """With ``pinned_class``: on its present pixels (weighted by its present probability) every logit is the present
    frame's at every horizon: the ego covers the same pixels of the view in every frame, and nothing moves onto them."""
    pin_argmax: bool = False
    """With ``pinned_class``: the class covers exactly the present frame's argmax pixels of it in every future frame,
    and no others (every logit there the present's; elsewhere its logit 10 nats below the rest): the soft pins above
    let the ego grow a halo at late horizons. On the 64 tuning windows, weight-free on the
    shipped weights: M_perception +10.0% -> +10.9% at the junctions, +3.4% -> +4.8% on the racetrack."""
    warp_depth: bool = True
    """With ``present_path="warp"``: the present depth moves along the flow with the segmentation; off, it stays
    in place and only the correction changes it. Our depth label is the free-space range along each bearing
    from the ego (``pfp_rl.envs.labels.free_space_depth``), a field of the view more than of the ground."""
    present_depth: str = "head"
    """With a present path, where the present frame's depth comes from: ``"head"``, the single-frame depth head;
    ``"rays"``, the depth label's own ray cast run on the present frame's class probabilities (the expected
    log-range of the first blocking pixel, ``pfp_rl.models.ray_depth``). No weights either way."""
    depth_cast_weight: float = 0.0
    """With a present path: the weight w of each future frame's own ray cast in its log-depth,
    ``w * cast(softmax(logits)) + (1 - w) * (anchored log-depth + correction)``, where the cast is the depth
    label's (``pfp_rl.models.ray_depth``) run on that frame's predicted class probabilities, so the depth moves
    with the predicted scene. 0: the anchored depth alone. No weights either way."""
    learned_flow: bool = True
    """With ``present_path="warp"``: the future flow adds what the decoders (and ``rigid_flow``) predict from g to
    the observed flow (``odometry``, ``present_flow``); False keeps the observed flow alone, the weights unused:
    on scenes unlike the training data the learned flow was measured to hurt (docs/LEARNING.md)."""

    vehicle_motion: bool = False
    """With ``present_path="warp"`` and ``odometry``: move each other car of the present frame at the velocity it was
    seen moving from frame t-1 to t (``pfp_rl.models.vehicle_motion``: connected components of the present's vehicle
    pixels, matched by overlap to frame t-1 moved along the odometry), instead of with the static scene, which is
    all a backward warp can do. No weights."""
    vehicle_top_speed: float = 30.0
    """With ``vehicle_motion``: the fastest (m/s) a tracked car may move against the static scene, which sets how far
    the tracker searches, ``ceil(vehicle_top_speed / data.frame_rate / data.metres_per_pixel)`` pixels per frame
    (30 m/s: 8 px at 5 Hz and 0.75 m/px). A faster car is not matched and moves with the scene. 30 against 15 m/s:
    +1.5 and +0.6 points on the highway's and merge's tuning windows, within 0.07 at the junctions (docs/LEARNING.md,
    "Other cars at their own velocity"). No weights."""

    def __post_init__(self) -> None:
        _positive_ints("decoder.channels", tuple(self.channels))
        require(len(self.channels) == 3, f"decoder.channels must have 3 entries, got {self.channels!r}.")
        require(self.present_path in PRESENT_PATHS,
               f"Unknown decoder.present_path {self.present_path!r}; expected one of {PRESENT_PATHS}.")
        require(isinstance(self.pinned_class, int) and self.pinned_class >= -1,
               f"decoder.pinned_class must be a class index or -1 (none), got {self.pinned_class!r}.")
        require(not self.pin_segmentation or self.pinned_class >= 0,
               "decoder.pin_segmentation=True keeps the pinned class's logit in place: set decoder.pinned_class too "
               f"(the ego is class 4), got {self.pinned_class}.")
        require(not self.pin_footprint or self.pinned_class >= 0,
               "decoder.pin_footprint=True keeps the pinned class's pixels in place: set decoder.pinned_class too "
               f"(the ego is class 4), got {self.pinned_class}.")
        require(not self.vehicle_motion or (self.present_path == "warp" and self.odometry),
                "decoder.vehicle_motion=True tracks the cars against the ego's odometry and moves them with the present "
                f"path's warp: set decoder.present_path='warp' and decoder.odometry=True too (got present_path="
                f"{self.present_path!r}, odometry={self.odometry}).")
        require(isinstance(self.vehicle_top_speed, (int, float)) and not isinstance(self.vehicle_top_speed, bool)
                and self.vehicle_top_speed > 0,
                f"decoder.vehicle_top_speed is a speed in m/s > 0; got {self.vehicle_top_speed!r}.")
        require(not self.pin_argmax or self.pinned_class >= 0,
               "decoder.pin_argmax=True gives the pinned class its present pixels: set decoder.pinned_class too "
               f"(the ego is class 4), got {self.pinned_class}.")
        require(self.forecast_top_speed is None or (isinstance(self.forecast_top_speed, (int, float))
                                                     and not isinstance(self.forecast_top_speed, bool)
                                                     and self.forecast_top_speed > 0),
                f"decoder.forecast_top_speed is a speed in m/s > 0, or none for no limit; got "
                f"{self.forecast_top_speed!r}.")
        require(self.forecast_stopped_speed is None or (isinstance(self.forecast_stopped_speed, (int, float))
                                                         and not isinstance(self.forecast_stopped_speed, bool)
                                                         and self.forecast_stopped_speed > 0),
                f"decoder.forecast_stopped_speed is a speed in m/s > 0, or none for no floor; got "
                f"{self.forecast_stopped_speed!r}.")
        require(isinstance(self.forecast_gain, (int, float)) and not isinstance(self.forecast_gain, bool)
                and 0.0 <= self.forecast_gain <= 1.0,
                f"decoder.forecast_gain is the share of the forecast's residuals kept, in [0, 1]; got "
                f"{self.forecast_gain!r}.")
        require(isinstance(self.forecast_speed_gain, (int, float)) and not isinstance(self.forecast_speed_gain, bool)
                and 0.0 <= self.forecast_speed_gain <= 1.0,
                f"decoder.forecast_speed_gain is the share of the speed forecast's residuals kept, in [0, 1]; got "
                f"{self.forecast_speed_gain!r}.")
        require(isinstance(self.forecast_members, int) and not isinstance(self.forecast_members, bool)
                and self.forecast_members >= 1,
                f"decoder.forecast_members is how many forecasts are averaged, an int >= 1; got "
                f"{self.forecast_members!r}.")
        require(self.odometry_controls in ODOMETRY_CONTROLS,
                f"Unknown decoder.odometry_controls {self.odometry_controls!r}; expected one of {ODOMETRY_CONTROLS}.")
        require(not self.freeze_odometry or self.odometry,
               "decoder.freeze_odometry=True keeps the odometry map as calibrated: set decoder.odometry=true too.")
        require(self.warp_depth or self.present_path == "warp",
                f"decoder.warp_depth=False keeps the warp's depth in place: it needs decoder.present_path='warp', "
                f"got {self.present_path!r}.")
        require(self.present_depth in PRESENT_DEPTHS,
                f"Unknown decoder.present_depth {self.present_depth!r}; expected one of {PRESENT_DEPTHS}.")
        require(self.present_depth == "head" or self.present_path != "none",
                f"decoder.present_depth={self.present_depth!r} is the present path's depth: it needs "
                f"decoder.present_path='repeat' or 'warp', got {self.present_path!r}.")
        require(isinstance(self.depth_cast_weight, (int, float)) and not isinstance(self.depth_cast_weight, bool)
                and 0.0 <= self.depth_cast_weight <= 1.0,
                f"decoder.depth_cast_weight is a weight in [0, 1] (0: the anchored depth alone), got {self.depth_cast_weight!r}.")
        require(self.depth_cast_weight == 0.0 or self.present_path != "none",
                f"decoder.depth_cast_weight={self.depth_cast_weight} mixes the cast into the present path's depth: it needs "
                f"decoder.present_path='repeat' or 'warp', got {self.present_path!r}.")
        require(self.learned_flow or self.present_path == "warp",
                f"decoder.learned_flow=False keeps the warp's observed flow alone: it needs decoder.present_path='warp', "
                f"got {self.present_path!r}.")
        for flag in ("rigid_flow", "present_flow", "odometry", "detach_warp"):
            require(not getattr(self, flag) or self.present_path == "warp",
                   f"decoder.{flag}=True needs decoder.present_path='warp', got {self.present_path!r}.")

    @property
    def forecasts_ego_controls(self) -> bool:
        """Whether the odometry reads the ego's forecast controls (``odometry_controls="predicted"``, which needs
        ``odometry``): the model then has an :class:`~pfp_rl.models.ego_motion.EgoControlPredictor`."""
        return self.odometry and self.odometry_controls == "predicted"

    @property
    def odometry_lag(self) -> int:
        """Frames from the present back to the last frame whose applied controls the odometry reads: 0
        (``"next"``) or 1 (``"last"``, and ``"predicted"``, whose forecast starts from them)."""
        return int(self.odometry_controls != "next")


@dataclass(frozen=True)
class ControlConfig:
    """Control head C (section 3.5) with one branch per command."""

    conv_channels: tuple[int, ...] = (64, 32)
    """Stride-2 convolutions compressing z_t (paper: [64, 32])."""
    trunk: tuple[int, ...] = (1024, 512, 256)
    """Shared dense layers (the paper's first dense layers)."""
    branch: tuple[int, ...] = (128, 64, 32, 16)
    """Dense layers of each command branch, followed by a final layer to 4 outputs."""
    pool_size: int = 1
    """The compressed z_t is average-pooled to pool_size x pool_size and flattened (1: a global average,
    which keeps no layout; the paper does not say how it flattens)."""
    speed_offset: float = 0.0
    """m/s added to the speed output: the expert data's mean speed (0 = the paper's raw units)."""
    speed_scale: float = 1.0
    """m/s per unit of the speed and acceleration outputs, and the unit of their errors in the control
    loss: the expert data's speed std (1 = the paper's raw units)."""
    steering_scale: float = 1.0
    """rad per unit of the steering and steering-rate outputs and of their loss errors: the data's std."""
    detach_dynamics: bool = False
    """Keep the control loss's gradient out of the shared perception and dynamics (the head still learns
    on z_t); False trains them jointly, as the paper does."""
    speed_input: bool = False
    """The ego's measured speed at the present frame joins z_t's pooled features before the trunk (normalised
    by ``speed_offset`` and ``speed_scale``), as in conditional imitation learning (Codevilla et al. 2018);
    the head then reads ``"speed"``. Off in the paper, whose control head sees only z_t."""

    def __post_init__(self) -> None:
        for name in ("speed_scale", "steering_scale"):
            require(getattr(self, name) > 0, f"control.{name} must be > 0, got {getattr(self, name)}.")
        _positive_ints("control.conv_channels", self.conv_channels)
        require(isinstance(self.pool_size, int) and self.pool_size >= 1,
               f"control.pool_size must be a positive int, got {self.pool_size!r}.")
        _positive_ints("control.trunk", self.trunk, allow_empty=True)
        _positive_ints("control.branch", self.branch, allow_empty=True)


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and discounts (section 3.6); defaults are the paper's."""

    gamma_future: float = 0.6
    lambda_segmentation: float = 1.0
    lambda_depth: float = 1.0
    lambda_flow: float = 0.5
    lambda_future_prediction: float = 1.0
    lambda_probabilistic: float = 0.005
    gamma_control: float = 0.7
    lambda_control: float = 1.0
    lambda_ego_controls: float = 1.0
    """Weight of the ego-control forecast's own loss (``decoder.odometry_controls="predicted"``; our addition): the
    squared error of each future frame's speed and steering, in the control config's units, averaged over the
    N_f frames. No other model has the term."""
    top_k_ratio: float = 0.25
    """Fraction of hardest pixels kept by the top-k cross-entropy (not given by the paper)."""
    flow_huber_delta: float = 1.0
    """Huber threshold of the flow loss, in pixels."""

    def __post_init__(self) -> None:
        for name in ("gamma_future", "gamma_control"):
            value = getattr(self, name)
            require(0 < value <= 1, f"loss.{name} must be in (0, 1], got {value}.")
        require(0 < self.top_k_ratio <= 1, f"loss.top_k_ratio must be in (0, 1], got {self.top_k_ratio}.")
        require(self.flow_huber_delta > 0, f"loss.flow_huber_delta must be > 0, got {self.flow_huber_delta}.")
        for f in dataclasses.fields(self):
            if f.name.startswith("lambda_"):
                require(getattr(self, f.name) >= 0, f"loss.{f.name} must be >= 0, got {getattr(self, f.name)}.")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (appendix A.2: Adam, lr 3e-4)."""

    lr: float = 3e-4
    batch_size: int = 8
    steps: int = 2000
    grad_clip: float = 5.0
    lr_final: float | None = None
    """None: Adam at ``lr`` throughout (the paper). Else the rate decays from ``lr`` to ``lr_final`` along a cosine
    over the ``steps`` (``pfp_rl.training.lr_schedule``); pre-training keeps its own constant ``pretrain_lr``."""
    pretrain_steps: int = 0
    """Single-frame perception pre-training steps before the encoder is frozen (0 = skip)."""
    pretrain_lr: float | None = None
    """Adam's lr in perception pre-training (None: ``lr``). The shipped recipe pre-trains at 1e-3 and then
    trains at 3e-4, in one run."""
    pretrain_keep_best: bool = False
    """Freeze the perception as it was at the pre-training's best held-out single-frame mIoU (measured every
    ``eval_every`` steps and at the last), not as the last step left it: at a constant rate the curve still swings
    by a few points between evaluations (docs/LEARNING.md, "The recipe's seeds, and the pre-training's best")."""
    eval_every: int = 500
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        require(self.lr > 0, f"train.lr must be > 0, got {self.lr}.")
        for name in ("batch_size", "steps", "eval_every", "checkpoint_every", "log_every"):
            require(getattr(self, name) >= 1, f"train.{name} must be >= 1, got {getattr(self, name)}.")
        require(self.grad_clip > 0, f"train.grad_clip must be > 0, got {self.grad_clip}.")
        require(self.pretrain_steps >= 0, f"train.pretrain_steps must be >= 0, got {self.pretrain_steps}.")
        require(self.lr_final is None or 0 < self.lr_final <= self.lr,
                f"train.lr_final must be in (0, train.lr = {self.lr}] (a decay), or none for a constant rate; got "
                f"{self.lr_final}.")
        require(self.pretrain_lr is None or self.pretrain_lr > 0,
                f"train.pretrain_lr must be None (train.lr) or > 0, got {self.pretrain_lr}.")


__all__ = ["PRESETS", "TEMPORAL_BLOCK_ABLATIONS", "TEMPORAL_MODELS", "ControlConfig", "DataConfig", "DecoderConfig",
           "DistributionConfig", "DynamicsConfig", "FutureConfig", "LossConfig", "PerceptionConfig", "PresentPath",
           "TemporalModelName", "TrainConfig", "require"]
