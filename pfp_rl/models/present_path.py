"""A present-frame path into the future decoders (our departure from the paper, issue 11).

The paper decodes every future frame from the future feature g alone, so its decoders must redraw the
whole scene from an 8x8 (cpu preset) state: measured, even decoders trained only to reproduce the
present frame stayed below *Repeat frame*. :class:`PresentAnchoredDecoders` anchors the prediction on
the present frame instead:

- the present frame's segmentation logits and depth come from the pre-trained single-frame heads
  (:class:`~pfp_rl.models.perception.SingleFrameHeads`) on its semantic features (the branch's output,
  or the finer output of an earlier stage, ``present_stage``);
- with ``warp=True`` they are pushed along the flow predicted for each future frame
  (:func:`backward_warp`), so the scene scrolls and cars move. That flow is the flow decoder's output,
  plus optionally the ego's rigid motion (``rigid_flow``), the flow observed between the last two
  frames by a pre-trained flow estimator (``present_flow``: training then starts at constant motion)
  and the ego's present motion from its speed and steering (``odometry``, :mod:`pfp_rl.models.odometry_flow`);
- the paper's decoders on g add a correction: to the logits, and to the log-depth.

:meth:`PresentAnchoredDecoders.anchor` computes what the frames are anchored on once, and
:meth:`~PresentAnchoredDecoders.step` decodes one future frame from it: the model's forward and the
imagined rollouts of :class:`~pfp_rl.envs.world_model.PFPWorldModelEnv` run the same code.

The correction heads and (with ``warp``) the flow head start at zero, so at step 0 every future frame
is exactly the present frame's own prediction: training starts at Repeat frame (of the perception's
labels) instead of from blobs. The ego sits at a fixed pixel of an ego-centred view, so its flow is 0;
``pinned_class`` (the ego) scales the predicted flow by ``1 - p(class)`` of the present frame, which the
model knows from its own segmentation, so a smeared flow does not carry the ego away over 10 steps.
The warp still carries the ego's logits onto the pixels that sample from inside its footprint, a trail
behind the car in every frame; ``pin_segmentation`` keeps the pinned class's logit channel as the present
frame's instead, unwarped and uncorrected, at every horizon (switched on in the previous shipped model
without retraining, 64 tuning windows: M_perception +4.0% -> +5.8%, docs/LEARNING.md). The corrections
still reach the ego's pixels through the other classes' logits; ``pin_footprint`` keeps every logit there as
the present frame's. Still the ego grew by a halo at late horizons (the corrections lower the other classes'
logits next to it below its pinned one: ego IoU 0.875 at +2 s on the report intersection); ``pin_argmax``
decides its pixels outright: the present frame's argmax pixels of the class, in every future frame, and no
others. ``warp_depth=False`` moves only the logits: the depth label is the free-space range
along each bearing from the ego, a field of the view that the scene scrolling through it hardly changes.

The flow predicted for frame t+i is its flow label's: the displacement that leads to it from frame
t+i-1 (:func:`pfp_rl.data.sampling.flows_into_frames`), so the flows of frames t+1 .. t+i are the steps
that reach frame t+i. Backward warping samples each target pixel at ``p - flow(p)``, which is exact for
uniform motion and differentiable in the flow. The steps' flows compose into one displacement per
horizon, so the present is resampled once per future frame, not once per step (measured with the
true flows on 64 held-out windows: mIoU at +2 s 0.420 stepwise, 0.452 composed).
"""
from __future__ import annotations

import torch
from torch import nn

from pfp_rl.models.decoders import FutureDecoders
from pfp_rl.models.layers import flatten_batch, unflatten_batch
from pfp_rl.models.odometry_flow import OdometryFlow
from pfp_rl.models.perception import PerceptionEncoder, SingleFrameHeads
from pfp_rl.models.ray_depth import RayCastDepth
from pfp_rl.models.rigid_flow import RigidFlowHead
from pfp_rl.models.vehicle_motion import VehicleMotion
from pfp_rl.models.warp import backward_warp

__all__ = ["PresentAnchoredDecoders"]


def _zero_(layer: nn.Conv2d) -> None:
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)


class PresentAnchoredDecoders(nn.Module):
    """Future segmentation, depth and flow as the present frame's prediction, warped and corrected.

    Args:
        decoders: the paper's decoders on g; their segmentation and depth outputs become corrections
            (final layers zero-initialised by :meth:`zero_corrections`), their flow output is the
            predicted flow.
        present_heads: single-frame segmentation and depth heads on the semantic features (the ones
            perception pre-training trains, :func:`pfp_rl.training.pretrain.pretrain_perception`).
        encoder: the perception encoder whose semantic branch the heads read.
        present_index: t, the present frame's index in the sequence.
        present_stage: which features of the semantic branch the heads read (-1: its output, the
            model's features; k: the output of stride-2 stage k, finer).
        warp: move the present prediction along the predicted flow (else it is only repeated).
        pinned_class: a class whose pixels never move in the view (the ego), or None; its flow is 0.
        rigid_flow: a head adding the ego's rigid motion to the predicted flow (:mod:`pfp_rl.models.
            rigid_flow`), or None.
        present_flow: a flow estimator on frames (t-1, t) (:class:`~pfp_rl.models.flow_estimator.
            FlowEstimator`, pre-trained with the perception): the flow it observes is added to every
            future frame's flow, or None.
        odometry: the ego's motion over one frame from its speed and steering
            (:class:`~pfp_rl.models.odometry_flow.OdometryFlow`), added to every future frame's flow, or None;
            the calls then take ``speed`` and ``steering`` [*, S, 1] beside the pixels (frame i's: those
            applied from frame i to i+1, as datasets store them).
        odometry_frame: whose speed and steering the odometry reads (default t: the ego's next control, its
            own decision at t, the motion into frame t+1; t - 1: the last applied one, known at t, the motion
            into the present frame, extrapolated; ``decoder.odometry_controls``).
        detach_warp: the warp moves the present along the flow without passing the segmentation and depth
            losses' gradient into it: the flow then learns from the flow labels alone.
        pin_segmentation: the pinned class's logit is the present frame's at every horizon (not warped, not
            corrected), so the warp leaves no trail of it; needs ``pinned_class``.
        pin_footprint: on the pinned class's present pixels (weighted by its present probability), every logit is
            the present frame's: the ego covers the same pixels at every horizon, and nothing moves onto them;
            needs ``pinned_class``.
        pin_argmax: the pinned class covers exactly the present frame's argmax pixels of it in every future frame:
            there every logit is the present's, and elsewhere the class's logit is :attr:`SUPPRESSION` below the
            others' maximum. Needs ``pinned_class``.
        warp_depth: with ``warp``, move the present log-depth along the flow with the logits; False keeps it
            in place (then only corrected): the depth label is a free-space range along each bearing from
            the ego (:func:`pfp_rl.envs.labels.free_space_depth`), a field tied to the view, not to the ground.
        ray_depth: the present depth as the depth label's ray cast of the present class probabilities
            (:class:`~pfp_rl.models.ray_depth.RayCastDepth`, ``decoder.present_depth="rays"``) instead of the
            depth head's; None: the head's.
        depth_cast: the depth label's ray cast (:class:`~pfp_rl.models.ray_depth.RayCastDepth`) that
            ``depth_cast_weight`` runs on each future frame's predicted class probabilities, or None.
        depth_cast_weight: w in each future frame's log-depth ``w * cast + (1 - w) * (anchored + correction)``
            (``decoder.depth_cast_weight``): the cast moves the depth with the predicted scene, where the
            anchored depth stays where the present put it; 0 (default): the anchored depth alone.
        learned_flow: add the flow decoded from g (and the rigid head's) to the observed flow; False moves the
            present along the observed flow alone (the ego's odometry, the estimator's): for scenes unlike the
            training data, where the learned flow was measured to hurt (docs/LEARNING.md).
        vehicle_motion: a tracker that moves each other car at the velocity it was seen moving from frame t-1 to t
            (:class:`~pfp_rl.models.vehicle_motion.VehicleMotion`, ``decoder.vehicle_motion``), or None: the cars
            move with the static scene. Needs ``odometry`` (the static scene's motion from t-1 to t) and ``warp``.

    Holds no weights of its own: the decoders and the heads are parts of the model (``"decoders"``,
    ``"present_heads"``, ``"rigid_flow"``, ``"odometry"``).

    Shapes:
        g [*, N_f, C_d, h, w], pixels [*, S, 3, H, W] -> (segmentation logits [*, N_f, K, H, W],
        depth [*, N_f, 1, H, W] > 0, flow [*, N_f, 2, H, W] in pixels)
    """

    SUPPRESSION = 10.0
    """Nats below the other logits' maximum that ``pin_argmax`` puts the pinned class's logit off its present
    pixels: its probability there stays under 5e-5, and a label pixel of the class that the present frame missed
    costs at most about 10 nats of cross-entropy, so the pin trains as it predicts."""

    MIN_DEPTH = 1e-2
    """Metres; the floor of :class:`~pfp_rl.models.decoders.PositiveDepth` (the depth loss takes the log)."""

    def __init__(self, decoders: FutureDecoders, present_heads: SingleFrameHeads, encoder: PerceptionEncoder, *,
                 present_index: int, warp: bool, present_stage: int = -1, pinned_class: int | None = None,
                 rigid_flow: RigidFlowHead | None = None, present_flow: nn.Module | None = None,
                 odometry: OdometryFlow | None = None, odometry_frame: int | None = None, detach_warp: bool = False,
                 pin_segmentation: bool = False, pin_footprint: bool = False, pin_argmax: bool = False,
                 warp_depth: bool = True,
                 ray_depth: RayCastDepth | None = None, depth_cast: RayCastDepth | None = None,
                 depth_cast_weight: float = 0.0, learned_flow: bool = True,
                 vehicle_motion: VehicleMotion | None = None) -> None:
        super().__init__()
        if vehicle_motion is not None and (odometry is None or not warp or present_index < 1):
            raise ValueError("vehicle_motion tracks the cars against the static scene's motion from frame t-1 to t: "
                             "it needs warp=True, an odometry and a frame before the present (present_index >= 1); "
                             f"got warp={warp}, odometry={odometry is not None}, present_index={present_index}.")
        if not 0.0 <= depth_cast_weight <= 1.0:
            raise ValueError(f"depth_cast_weight is a weight in [0, 1], got {depth_cast_weight}.")
        if depth_cast_weight > 0 and depth_cast is None:
            raise ValueError(f"depth_cast_weight={depth_cast_weight} mixes in a ray cast: pass depth_cast "
                             "(a pfp_rl.models.ray_depth.RayCastDepth of the view) too.")
        for name, on in (("pin_segmentation", pin_segmentation), ("pin_footprint", pin_footprint),
                         ("pin_argmax", pin_argmax)):
            if on and pinned_class is None:
                raise ValueError(f"{name}=True keeps the pinned class in place: pass pinned_class too.")
        self.odometry_frame = present_index if odometry_frame is None else odometry_frame
        if not 0 <= self.odometry_frame <= present_index:
            raise ValueError(f"odometry_frame must be in [0, present_index = {present_index}] (the controls of an "
                             f"observed frame), got {self.odometry_frame}.")
        self.decoders, self.present_heads, self.rigid_flow = decoders, present_heads, rigid_flow
        self.present_flow, self.odometry = present_flow, odometry
        # The encoder is the model's first stage already: held by reference, not registered a second time,
        # so the state dict (and every checkpoint) lists its weights once.
        self._encoder = (encoder,)
        self.present_index, self.present_stage = present_index, present_stage
        self.warp, self.pinned_class, self.detach_warp = warp, pinned_class, detach_warp
        self.pin_segmentation, self.pin_footprint, self.warp_depth = pin_segmentation, pin_footprint, warp_depth
        self.pin_argmax = pin_argmax
        self.ray_depth, self.learned_flow = ray_depth, learned_flow
        self.depth_cast, self.depth_cast_weight = depth_cast, float(depth_cast_weight)
        self.vehicle_motion = vehicle_motion

    @staticmethod
    def zero_corrections(decoders: FutureDecoders, *, warp: bool) -> None:
        """Zero the final layers of the correction heads (and of the flow head with ``warp``), once, when
        the model is built: the future frames then start as the present frame's prediction."""
        _zero_(decoders.segmentation.head)
        _zero_(decoders.depth[0].head)
        if warp:
            _zero_(decoders.flow.head)

    def present(self, pixels: torch.Tensor, frame: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The present frame's own prediction (or observed frame ``frame``'s):
        [*, S, 3, H, W] -> (logits [*, K, H, W], log-depth [*, 1, H, W])."""
        frames, lead = flatten_batch(pixels[..., self.present_index if frame is None else frame, :, :, :], 3)
        logits, depth = self.present_heads(self._encoder[0].encode_frames(frames, stage=self.present_stage))
        log_depth = depth.log() if self.ray_depth is None else self.ray_depth(logits.softmax(-3))
        return unflatten_batch(logits, lead), unflatten_batch(log_depth, lead)

    def observed_flow(self, pixels: torch.Tensor) -> torch.Tensor:
        """The flow from frame t-1 to the present frame t, from the pre-trained flow estimator:
        [*, S, 3, H, W] -> [*, 2, H, W]."""
        t = self.present_index
        previous, lead = flatten_batch(pixels[..., t - 1, :, :, :], 3)
        current, _ = flatten_batch(pixels[..., t, :, :, :], 3)
        return unflatten_batch(self.present_flow(previous, current), lead)

    def anchor(self, pixels: torch.Tensor, speed: torch.Tensor | None = None,
               steering: torch.Tensor | None = None, *, with_odometry: bool = True,
               with_vehicles: bool = True) -> dict[str, torch.Tensor]:
        """What every future frame is anchored on, computed once from the context.

        Returns ``present`` (the present frame's logits and log-depth, [*, K + 1, H, W]), ``keep``
        ([*, 1, H, W]: 1 - p(pinned class), or ones) and ``observed_flow`` ([*, 2, H, W]: the flow the
        estimator saw from t-1 to t plus the odometry's flow of the frame it reads, or zeros), from pixels
        [*, S, 3, H, W] (and with ``odometry`` the speed and steering [*, S, 1]; only frame
        ``odometry_frame``'s are read). ``with_odometry=False`` leaves the odometry's flow out (imagined
        rollouts that add each step's own, :class:`~pfp_rl.envs.imagination.ActionOdometryImaginationStep`).
        With ``vehicle_motion`` it adds the tracked cars, ``vehicles`` [*, N, H, W] and ``vehicle_velocity``
        [*, N, 2] (:meth:`~pfp_rl.models.vehicle_motion.VehicleMotion.track`; frame t-1's speed and steering read),
        unless ``with_vehicles=False``: the cars then move with the scene.
        """
        logits, log_depth = self.present(pixels)
        keep = torch.ones_like(log_depth)
        if self.pinned_class is not None:
            keep = 1.0 - logits.softmax(-3)[..., self.pinned_class : self.pinned_class + 1, :, :]
        observed = (self.observed_flow(pixels) if self.present_flow is not None
                    else torch.zeros(*log_depth.shape[:-3], 2, *log_depth.shape[-2:], device=log_depth.device))
        if self.odometry is not None and with_odometry:
            if speed is None or steering is None:
                raise ValueError("This model's flow starts from the ego's odometry (decoder.odometry=True): pass "
                                 "'speed' and 'steering' [*, S, 1] (m/s, rad) beside the pixels.")
            i = self.odometry_frame
            observed = observed + self.odometry(*(x[..., i, :].to(observed.dtype) for x in (speed, steering)))
        anchor = {"present": torch.cat([logits, log_depth], dim=-3), "keep": keep, "observed_flow": observed}
        if self.vehicle_motion is not None and with_vehicles:
            anchor.update(self._tracked_vehicles(pixels, logits, speed, steering))
        return anchor

    def _tracked_vehicles(self, pixels: torch.Tensor, logits: torch.Tensor, speed: torch.Tensor | None,
                          steering: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """``vehicle_motion``'s cars of the present frame, tracked against frame t-1 moved along the odometry's flow
        of frame t-1's controls: [*, S, 3, H, W], logits [*, K, H, W], speed, steering [*, S, 1] -> ``vehicles``
        [*, N, H, W], ``vehicle_velocity`` [*, N, 2]."""
        if speed is None or steering is None:
            raise ValueError("decoder.vehicle_motion tracks the cars against the ego's motion from frame t-1 to t: "
                             "pass 'speed' and 'steering' [*, S, 1] (m/s, rad) beside the pixels.")
        t = self.present_index
        previous, _ = self.present(pixels, frame=t - 1)
        scene = self.odometry(*(x[..., t - 1, :].to(logits.dtype) for x in (speed, steering)))
        flat = [flatten_batch(x, 3)[0] for x in (logits, previous, scene)]
        tracked = self.vehicle_motion.track(*flat)
        lead = logits.shape[:-3]
        return {"vehicles": unflatten_batch(tracked["vehicles"], lead),
                "vehicle_velocity": tracked["vehicle_velocity"].reshape(*lead, *tracked["vehicle_velocity"].shape[-2:])}

    def corrections(self, g: torch.Tensor, *, depth: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """From future features g [*, C_d, h, w]: (logit correction [*, K, H, W], log-depth correction
        [*, 1, H, W], flow [*, 2, H, W] before the observed flow and the pin). ``depth=False`` skips the depth
        decoder (a third of the decoding) and returns a zero depth correction: for rollouts that do not
        read depth, such as a planner's."""
        if depth:
            seg_correction, depth_correction, flow = self.decoders.decode(g, FutureDecoders.HEADS, positive_depth=False)
        else:
            seg_correction, flow = self.decoders.decode(g, ("segmentation", "flow"))
            depth_correction = torch.zeros_like(flow[..., :1, :, :])
        if self.rigid_flow is not None:
            flow = flow + self.rigid_flow(g)
        if not self.learned_flow:
            flow = torch.zeros_like(flow)
        return seg_correction, depth_correction, flow

    def anchored_step(self, anchor: dict[str, torch.Tensor], seg_correction: torch.Tensor,
                      depth_correction: torch.Tensor, flow: torch.Tensor, displacement: torch.Tensor, *,
                      cast: bool = True, horizon: torch.Tensor | int = 0
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One future frame: (segmentation logits, depth, flow, displacement from the present).

        ``displacement`` [*, 2, H, W] is the previous frame's (zeros before the first): the steps' flows
        compose into one field per horizon and the present is sampled once from it, since repeated
        bilinear resampling would blur thin lane markings away within a few steps. ``cast=False`` leaves
        ``depth_cast_weight``'s ray cast out (rollouts that do not read depth). ``horizon`` (int, or [*, 1]) is the
        frame's index after the present, which ``vehicle_motion`` moves the tracked cars by (0: not at all).
        """
        flow = (flow + anchor["observed_flow"]) * anchor["keep"]  # the pinned class neither moves nor flows
        present = anchor["present"]
        k = present.shape[-3] - 1
        before = displacement
        if self.warp:
            moving = flow.detach() if self.detach_warp else flow
            displacement = moving + backward_warp(displacement, moving)
            moved = backward_warp(present if self.warp_depth else present[..., :k, :, :], displacement)
            present = torch.cat([moved, present[..., moved.shape[-3]:, :, :]], dim=-3)  # the depth kept, or none
        log_depth = present[..., k:, :, :] + depth_correction
        logits = present[..., :k, :, :] + seg_correction
        if self.vehicle_motion is not None and "vehicles" in anchor:
            logits, flow = self._moved_vehicles(logits, flow, displacement, before, anchor, horizon)
        if self.pin_segmentation:
            e = self.pinned_class
            logits = torch.cat([logits[..., :e, :, :], anchor["present"][..., e : e + 1, :, :], logits[..., e + 1 :, :, :]],
                               dim=-3)
        if self.pin_footprint:  # keep = 1 - p(pinned class) of the present frame
            logits = logits + (1.0 - anchor["keep"]) * (anchor["present"][..., :k, :, :] - logits)
        if self.pin_argmax:
            logits = self._argmax_pinned(logits, anchor["present"][..., :k, :, :])
        if cast and self.depth_cast_weight > 0:
            w = self.depth_cast_weight
            log_depth = w * self.depth_cast(logits.softmax(-3)) + (1.0 - w) * log_depth
        return logits, log_depth.exp().clamp_min(self.MIN_DEPTH), flow, displacement

    def _moved_vehicles(self, logits: torch.Tensor, flow: torch.Tensor, displacement: torch.Tensor,
                        previous_displacement: torch.Tensor, anchor: dict[str, torch.Tensor],
                        horizon: torch.Tensor | int) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`~pfp_rl.models.vehicle_motion.VehicleMotion.move` over any leading dims: logits [*, K, H, W],
        flow, displacement, previous_displacement [*, 2, H, W] -> (logits, flow)."""
        lead = logits.shape[:-3]
        moved = self.vehicle_motion.move(*(flatten_batch(x, 3)[0] for x in (logits, flow, displacement,
                                                                               previous_displacement,
                                                                               anchor["vehicles"])),
                                         anchor["vehicle_velocity"].reshape(-1, *anchor["vehicle_velocity"].shape[-2:]),
                                         horizon)
        return tuple(unflatten_batch(x, lead) for x in moved)

    def _argmax_pinned(self, logits: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """``pin_argmax``: the present logits on the present's argmax pixels of the pinned class, and its logit
        :attr:`SUPPRESSION` below the others' maximum elsewhere. [*, K, H, W] (both) -> [*, K, H, W]."""
        e = self.pinned_class
        footprint = present.argmax(-3, keepdim=True) == e
        logits = torch.where(footprint, present, logits)
        others = torch.cat([logits[..., :e, :, :], logits[..., e + 1 :, :, :]], dim=-3).amax(-3, keepdim=True)
        pinned = torch.where(footprint, logits[..., e : e + 1, :, :], others - self.SUPPRESSION)
        return torch.cat([logits[..., :e, :, :], pinned, logits[..., e + 1 :, :, :]], dim=-3)

    def step(self, g: torch.Tensor, anchor: dict[str, torch.Tensor], displacement: torch.Tensor, *,
             depth: bool = True, horizon: torch.Tensor | int = 0
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`anchored_step` from one future feature g [*, C_d, h, w] (imagined rollouts); ``depth=False``:
        the depth returned is the present's, moved but not corrected (see :meth:`corrections`)."""
        return self.anchored_step(anchor, *self.corrections(g, depth=depth), displacement, cast=depth, horizon=horizon)

    def ego_flows(self, ego_speed: torch.Tensor, ego_steering: torch.Tensor) -> torch.Tensor:
        """The odometry's flow of each forecast frame's controls (``decoder.odometry_controls="predicted"``):
        speed, steering [*, N_f, 1] -> flow [*, N_f, 2, H, W]."""
        if self.odometry is None:
            raise ValueError("Forecast ego controls move the view through the odometry: this present path has none "
                             "(decoder.odometry=False).")
        return self.odometry(ego_speed.to(self.odometry.motion.weight.dtype),
                             ego_steering.to(self.odometry.motion.weight.dtype))

    def forward(self, g: torch.Tensor, pixels: torch.Tensor, speed: torch.Tensor | None = None,
                steering: torch.Tensor | None = None, ego_speed: torch.Tensor | None = None,
                ego_steering: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Future frames from g [*, N_f, C_d, h, w] and the context (see :meth:`anchor`); with the forecast ego
        controls ``ego_speed``, ``ego_steering`` [*, N_f, 1], step i's odometry reads frame t+i's forecast instead
        of the observed frame's."""
        forecast = ego_speed is not None
        anchor = self.anchor(pixels, speed, steering, with_odometry=not forecast)
        ego = self.ego_flows(ego_speed, ego_steering) if forecast else None
        corrections = self.corrections(g)  # all N_f frames in one decoder call
        displacement = torch.zeros_like(anchor["observed_flow"])
        outputs = []
        for i in range(g.shape[-4]):
            step = anchor if ego is None else dict(anchor, observed_flow=anchor["observed_flow"] + ego[..., i, :, :, :])
            *frame, displacement = self.anchored_step(step, *(c[..., i, :, :, :] for c in corrections), displacement,
                                                      horizon=i + 1)
            outputs.append(frame)
        return tuple(torch.stack(frames, dim=-4) for frames in zip(*outputs))
