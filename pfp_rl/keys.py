"""Every TensorDict key pfp_rl reads or writes, defined once.

Stored per time step in the expert replay buffer (sampled as ``[B, S]`` and then
viewed as batch ``[B]`` with time as the first feature dim, see ``pfp_rl.data.dataset``):

==============================  ===========  ==========================================
key                             dtype        shape per step
==============================  ===========  ==========================================
``PIXELS``                      uint8        [3, H, W]   the model's input image
``SEGMENTATION``                int64        [H, W]      class index, ``pfp_rl.envs.bev.CLASSES``
``DEPTH`` / ``DEPTH_VALID``     float / bool [1, H, W]   free-space range in metres
``FLOW`` / ``FLOW_VALID``       float / bool [2, H, W] / [1, H, W]  displacement, px (see below)
``SPEED``, ``STEERING``         float        [1]         m/s, rad (front-wheel angle)
``ACCELERATION``                float        [1]         m/s^2
``ACTION``                      float        [2]         (acceleration, steering) normalised to [-1, 1]
``COMMAND``                     int64        []          high-level command index
``EPISODE``                     int64        []          episode id, the replay slice key
==============================  ===========  ==========================================

``FLOW``: a stored row holds the displacement of its frame's pixels to the next frame (the env step that
leaves it); a sampled window gives each frame the displacement that leads to it from the frame before
(:func:`pfp_rl.data.sampling.flows_into_frames`), which a perception at that frame can see. Every
sampled batch, and so every loss, metric and baseline, uses the latter.

Model outputs, with batch dims ``[*]`` (time lives in the feature dims):
``FEATURES`` [*, S, C, h, w], ``DYNAMICS`` [*, S, Cd, h, w], ``PRESENT_LOC``/``PRESENT_SCALE``
[*, L], ``FUTURE_LOC``/``FUTURE_SCALE`` [*, L], ``LATENT`` [*, L], ``PRED_SEGMENTATION``
[*, N_f, K, H, W] (logits), ``PRED_DEPTH`` [*, N_f, 1, H, W], ``PRED_FLOW`` [*, N_f, 2, H, W],
``CONTROL_*`` [*, 1], and with ``decoder.odometry_controls="predicted"`` ``EGO_SPEED``/``EGO_STEERING``
[*, N_f, 1].
"""
from __future__ import annotations

# Stored data ---------------------------------------------------------------
PIXELS = "pixels"
LABELS = "labels"
SEGMENTATION = (LABELS, "segmentation")
DEPTH = (LABELS, "depth")
DEPTH_VALID = (LABELS, "depth_valid")
FLOW = (LABELS, "flow")
FLOW_VALID = (LABELS, "flow_valid")
SPEED = "speed"
STEERING = "steering"
ACCELERATION = "acceleration"
ACTION = "action"
COMMAND = "command"
MANOEUVRE = "manoeuvre"
EPISODE = "episode"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
REWARD = "reward"
NEXT = "next"

# Model outputs -------------------------------------------------------------
FEATURES = "features"
DYNAMICS = "dynamics"
PRESENT_LOC = ("present", "loc")
PRESENT_SCALE = ("present", "scale")
FUTURE_LOC = ("future", "loc")
FUTURE_SCALE = ("future", "scale")
LATENT = "latent"
PREDICTION = "prediction"
PRED_SEGMENTATION = (PREDICTION, "segmentation")
PRED_DEPTH = (PREDICTION, "depth")
PRED_FLOW = (PREDICTION, "flow")
CONTROL = "control"
CONTROL_SPEED = (CONTROL, "speed")
CONTROL_ACCELERATION = (CONTROL, "acceleration")
CONTROL_STEERING = (CONTROL, "steering")
CONTROL_STEERING_RATE = (CONTROL, "steering_rate")
FUTURE_FEATURES = "future_features"  # decoder input at each future step (ConvGRU output), [*, N_f, C, h, w]
EGO_FORECAST = "ego_forecast"  # decoder.odometry_controls="predicted": the ego's forecast controls
EGO_SPEED = (EGO_FORECAST, "speed")  # frame t+i's speed, i < N_f, m/s, [*, N_f, 1]
EGO_STEERING = (EGO_FORECAST, "steering")  # frame t+i's steering, rad, [*, N_f, 1]

# Real env and policies -----------------------------------------------------
TRANSITION = "transition"  # under "next": what one step of highway-env did (flow to the next frame, controls)
COMMAND_REFUSED = "command_refused"  # the expert could not follow the command (no such exit), bool
IS_INIT = "is_init"  # torchrl's InitTracker flag: the first frame of an episode, bool

# World-model env state -----------------------------------------------------
HIDDEN = "hidden"  # future predictor recurrent state g_t^{t+i}, [*, D, Cd, h, w]
ANCHOR = "anchor"  # imagined rollouts of a present-path model (pfp_rl.models.present_path):
ANCHOR_PRESENT = (ANCHOR, "present")  # the present frame's logits and log-depth, [*, K + 1, H, W]
ANCHOR_KEEP = (ANCHOR, "keep")  # 1 - p(pinned class), [*, 1, H, W]
ANCHOR_OBSERVED_FLOW = (ANCHOR, "observed_flow")  # flow seen from t-1 to t, [*, 2, H, W]
ANCHOR_DISPLACEMENT = (ANCHOR, "displacement")  # composed displacement from the present, [*, 2, H, W]
ANCHOR_SPEED = (ANCHOR, "speed")  # the ego's imagined speed at the frame, m/s, [*, 1] (action-driven odometry)
ANCHOR_EGO_FLOWS = (ANCHOR, "ego_flows")  # the odometry's flow of each forecast ego frame, [*, N_f, 2, H, W]
ANCHOR_STEP = (ANCHOR, "step")  # imagined steps so far, int64 [*, 1]
ANCHOR_VEHICLES = (ANCHOR, "vehicles")  # the present frame's tracked cars, 0/1, [*, N, H, W] (decoder.vehicle_motion)
ANCHOR_VEHICLE_VELOCITY = (ANCHOR, "vehicle_velocity")  # their velocities, px per frame (x, y), [*, N, 2]
PRIOR_ACTION = "prior_action"  # a planner's prior action, [*, 2]: imagined actions are residuals on it
IMAGINED = "imagined"  # what the scene reward read off an imagined step:
COLLISION_RISK = (IMAGINED, "collision_risk")  # p(vehicle) on the ego's ring, [*, 1]
OFF_ROAD_MASS = (IMAGINED, "off_road")  # p(off_road) there, [*, 1]
PROGRESS = (IMAGINED, "progress")  # predicted flow of static pixels, metres per frame, [*, 1]
