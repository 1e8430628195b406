"""Ego-centred, heading-aligned bird's-eye view of a highway-env road, with labels.

highway-env has no camera, so we rasterise our own view with numpy (no pygame: slower, and black
frames under ``SDL_VIDEODRIVER=dummy``). The ego sits at a fixed pixel, pointing up (towards row 0),
placed low in the image so that it sees further ahead than behind.

Geometry. Pixel ``(row, col)`` has its centre at forward ``f = (row_ego - row) * m`` and right
``r = (col - col_ego) * m`` metres from the ego (``m`` = metres per pixel). highway-env's world y axis
points down the screen, so a driver's right is ``(-sin h, cos h)`` for heading ``h``: the image is a
view from above, not a mirror image.

Labels per frame (``CLASSES``): off-road, road, lane marking, other vehicle, ego, obstacle;
a depth stand-in (see :func:`free_space_depth`) and, given the next frame, flow (see
:func:`flow_to_next`).

Examples:
    >>> import gymnasium as gym, highway_env
    >>> env = gym.make("roundabout-v1"); _ = env.reset(seed=0)
    >>> bev = BEVRasteriser(env.unwrapped.road, BEVSpec(image_size=(64, 64), metres_per_pixel=0.75))
    >>> frame = bev.render(env.unwrapped.vehicle, env.unwrapped.road)
    >>> frame.segmentation.shape, frame.pixels.shape
    ((64, 64), (3, 64, 64))
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import CircularLane, LineType, SineLane, StraightLane

from pfp_rl.envs.labels import (  # noqa: F401  (the classes are this module's public names too)
    CLASSES, EGO, EGO_ROW, LANE_MARKING, OBSTACLE, OFF_ROAD, ROAD, VEHICLE, ego_offsets, free_space_depth, view_rays,
)

# Dash pattern of highway-env's own striped lines (road/graphics.py), so pictures look alike.
_STRIPE_PERIOD = 4.33
_STRIPE_LENGTH = 3.0

# Appearance of the model's input image: deliberately not the label palette.
_BASE_RGB = np.array(
    [[78, 112, 62], [72, 72, 78], [235, 235, 225], [0, 0, 0], [40, 90, 210], [150, 95, 40]],
    dtype=np.float32,
)
_VEHICLE_RGB = np.array(
    [[200, 40, 40], [230, 200, 40], [240, 240, 240], [30, 30, 30], [40, 160, 70], [200, 110, 30],
     [120, 60, 160], [110, 170, 200]],
    dtype=np.float32,
)
_tokens = itertools.count()


class VehicleTracker:
    """Stable ids for vehicles, from a counter stored on each vehicle object.

    ``id()`` is reused by Python after intersection episodes delete vehicles, so it cannot track.
    The counter is per tracker (one per episode), so ids, and the vehicle colours drawn from them,
    are the same whenever an episode is replayed.
    """

    def __init__(self) -> None:
        self.token = next(_tokens)  # tells our tags from those of an earlier episode's tracker
        self.counter = itertools.count(1)

    def __call__(self, vehicle) -> int:
        tag = getattr(vehicle, "_pfp_uid", None)
        if tag is None or tag[0] != self.token:
            tag = (self.token, next(self.counter))
            vehicle._pfp_uid = tag
        return tag[1]


@dataclass(frozen=True)
class BEVSpec:
    """Size and scale of the bird's-eye view.

    Args:
        image_size: (H, W) in pixels, each in [8, 1024].
        metres_per_pixel: ground size of one pixel.
        ego_row: where the ego's centre sits, as a fraction of H from the top; in [0.5, 1) so the
            view sees at least as far ahead as behind.
        marking_width: painted line width in metres (default: one pixel, so lines stay visible).
    """

    image_size: tuple[int, int] = (64, 64)
    metres_per_pixel: float = 1.0
    ego_row: float = EGO_ROW
    marking_width: float | None = None

    def __post_init__(self) -> None:
        size = tuple(self.image_size)
        if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and 8 <= s <= 1024 for s in size):
            raise ValueError(
                f"image_size must be (H, W) with integers in [8, 1024], got {self.image_size!r}; "
                "e.g. (64, 64)."
            )
        if not (isinstance(self.metres_per_pixel, (int, float)) and 0.05 <= self.metres_per_pixel <= 10):
            raise ValueError(
                f"metres_per_pixel must be a number in [0.05, 10], got {self.metres_per_pixel!r}; "
                "about 1.0 suits highways and 0.5-0.75 intersections."
            )
        if not 0.5 <= self.ego_row < 1.0:
            raise ValueError(f"ego_row must be in [0.5, 1), got {self.ego_row!r}.")

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """(row, col) of the ego's centre, in continuous pixel coordinates (integers = centres)."""
        h, w = self.image_size
        return h * self.ego_row - 0.5, w / 2 - 0.5

    @property
    def line_width(self) -> float:
        return self.marking_width if self.marking_width is not None else self.metres_per_pixel

    def ego_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Forward and right offsets (metres) of every pixel centre from the ego. Shapes: [H*W] each."""
        return ego_offsets(self.image_size, self.metres_per_pixel, self.ego_row)

    def world_to_pixel(self, points: np.ndarray, ego_position: np.ndarray, ego_heading: float) -> np.ndarray:
        """World points [N, 2] -> continuous (col, row) pixel coordinates [N, 2] in this ego view."""
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        d = points - ego_position
        forward = d[:, 0] * c + d[:, 1] * s
        right = -d[:, 0] * s + d[:, 1] * c
        r0, c0 = self.ego_pixel
        m = self.metres_per_pixel
        return np.stack([c0 + right / m, r0 - forward / m], axis=1)


@dataclass
class BEVFrame:
    """One rendered frame. Shapes: pixels [3, H, W] uint8; segmentation [H, W] int64;
    instance [H, W] int64 (vehicle uid, -1 for static world); depth [1, H, W] float32 (m);
    depth_valid [1, H, W] bool; ego pose; poses of all moving things by uid (ego included)."""

    pixels: np.ndarray
    segmentation: np.ndarray
    instance: np.ndarray
    depth: np.ndarray
    depth_valid: np.ndarray
    ego_position: np.ndarray
    ego_heading: float
    poses: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)


class _Lanes:
    """The road network's lanes as flat arrays, for vectorised lateral/longitudinal coordinates."""

    def __init__(self, network, pad: float) -> None:
        self.lanes = [lane for a in network.graph.values() for b in a.values() for lane in b]
        for lane in self.lanes:
            if not isinstance(lane, (StraightLane, CircularLane)):  # SineLane is a StraightLane
                raise TypeError(
                    f"Lane type {type(lane).__name__} is not supported by the rasteriser; expected "
                    "StraightLane, SineLane or CircularLane."
                )
        self.boxes = np.array([self._box(lane, pad) for lane in self.lanes]).reshape(-1, 4)

    @staticmethod
    def _box(lane, pad: float) -> tuple[float, float, float, float]:
        half = lane.width / 2 + pad
        if isinstance(lane, CircularLane):
            (cx, cy), rad = lane.center, lane.radius + half
            return cx - rad, cy - rad, cx + rad, cy + rad
        ends = np.stack([lane.start, lane.end])
        if isinstance(lane, SineLane):
            half += abs(lane.amplitude)
        return (*(ends.min(0) - half), *(ends.max(0) + half))

    @staticmethod
    def local(lane, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised ``lane.local_coordinates``: points [N, 2] -> (s [N], r [N])."""
        if isinstance(lane, CircularLane):
            d = p - lane.center
            phi = np.arctan2(d[:, 1], d[:, 0])
            phi = lane.start_phase + (phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi
            s = lane.direction * (phi - lane.start_phase) * lane.radius
            return s, lane.direction * (lane.radius - np.hypot(d[:, 0], d[:, 1]))
        d = p - lane.start
        s = d @ lane.direction
        r = d @ lane.direction_lateral
        if isinstance(lane, SineLane):
            r = r - lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        return s, r


class BEVRasteriser:
    """Renders :class:`BEVFrame`s of one road (build a new one after each ``reset``).

    Args:
        road: highway-env ``Road``; its network must be static during the episode.
        spec: view size and scale.
        noise_std: std of the Gaussian pixel noise of the input image (0-255 scale).
        seed: seeds the image noise, so equal seeds give equal images.
    """

    def __init__(self, road, spec: BEVSpec, *, noise_std: float = 6.0, seed: int = 0) -> None:
        self.spec = spec
        self.lanes = _Lanes(road.network, pad=spec.line_width)
        self.noise_std = noise_std
        self.rng = np.random.default_rng(seed)
        self.uid = VehicleTracker()
        self.forward, self.right = spec.ego_grid()
        h, w = spec.image_size
        self.view_radius = spec.metres_per_pixel * math.hypot(h, w)
        self.rays = view_rays(spec.image_size, spec.metres_per_pixel, spec.ego_row)

    def world_points(self, ego_position: np.ndarray, ego_heading: float) -> np.ndarray:
        """World coordinates [H*W, 2] of every pixel centre."""
        c, s = math.cos(ego_heading), math.sin(ego_heading)
        x = ego_position[0] + self.forward * c - self.right * s
        y = ego_position[1] + self.forward * s + self.right * c
        return np.stack([x, y], axis=1)

    def road_classes(self, points: np.ndarray) -> np.ndarray:
        """Static classes (off-road / road / lane marking) of world points [N, 2] -> [N] int64."""
        out = np.full(len(points), OFF_ROAD, dtype=np.int64)
        lo, hi = points.min(0), points.max(0)
        b = self.lanes.boxes
        near = (b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1])
        marking = np.zeros(len(points), dtype=bool)
        half_line = self.spec.line_width / 2
        for i in np.flatnonzero(near):
            lane, box = self.lanes.lanes[i], b[i]
            idx = np.flatnonzero(
                (points[:, 0] >= box[0]) & (points[:, 0] <= box[2])
                & (points[:, 1] >= box[1]) & (points[:, 1] <= box[3])
            )
            if idx.size == 0:
                continue
            s, r = self.lanes.local(lane, points[idx])
            along = (s >= 0) & (s <= lane.length)
            out[idx[along & (np.abs(r) <= lane.width / 2)]] = ROAD
            for side, kind in enumerate(lane.line_types):
                if kind == LineType.NONE:
                    continue
                on_line = along & (np.abs(r - (side - 0.5) * lane.width) <= half_line)
                if kind == LineType.STRIPED:
                    on_line &= (s % _STRIPE_PERIOD) < _STRIPE_LENGTH
                marking[idx[on_line]] = True
        out[marking] = LANE_MARKING
        return out

    def render(self, ego, road) -> BEVFrame:
        """Render the view of ``ego`` over ``road.vehicles`` and ``road.objects``."""
        h, w = self.spec.image_size
        pos = np.asarray(ego.position, dtype=np.float64)
        points = self.world_points(pos, ego.heading)
        seg = self.road_classes(points)
        instance = np.full(len(points), -1, dtype=np.int64)
        colour = np.full(len(points), -1, dtype=np.int64)
        poses = {}
        # Obstacles first, then other vehicles, then the ego on top.
        things = [(o, False) for o in road.objects]
        things += [(v, True) for v in road.vehicles if v is not ego] + [(ego, True)]
        for thing, moves in things:
            if moves:
                uid = self.uid(thing)
                poses[uid] = (np.array(thing.position, dtype=np.float64), float(thing.heading))
            if np.linalg.norm(thing.position - pos) > self.view_radius + thing.diagonal:
                continue
            inside = self._rectangle(points, thing)
            if not moves:
                seg[inside] = OBSTACLE
                continue
            instance[inside] = uid
            colour[inside] = uid % len(_VEHICLE_RGB)
            seg[inside] = EGO if thing is ego else VEHICLE
        depth, visible = free_space_depth(seg, self.rays)
        return BEVFrame(
            pixels=self._appearance(seg, colour).reshape(h, w, 3).transpose(2, 0, 1).copy(),
            segmentation=seg.reshape(h, w),
            instance=instance.reshape(h, w),
            depth=depth.reshape(1, h, w).astype(np.float32),
            depth_valid=visible.reshape(1, h, w),
            ego_position=pos.copy(),
            ego_heading=float(ego.heading),
            poses=poses,
        )

    @staticmethod
    def _rectangle(points: np.ndarray, thing) -> np.ndarray:
        c, s = math.cos(thing.heading), math.sin(thing.heading)
        d = points - thing.position
        along = d[:, 0] * c + d[:, 1] * s
        across = -d[:, 0] * s + d[:, 1] * c
        return (np.abs(along) <= thing.LENGTH / 2) & (np.abs(across) <= thing.WIDTH / 2)

    def _appearance(self, seg: np.ndarray, colour: np.ndarray) -> np.ndarray:
        rgb = _BASE_RGB[seg]
        cars = seg == VEHICLE
        rgb[cars] = _VEHICLE_RGB[colour[cars]]
        if self.noise_std > 0:
            rgb = rgb + self.rng.normal(0.0, self.noise_std, size=rgb.shape).astype(np.float32)
        return np.clip(rgb, 0, 255).astype(np.uint8)


def flow_to_next(frame: BEVFrame, next_frame: BEVFrame, spec: BEVSpec) -> tuple[np.ndarray, np.ndarray]:
    """Where the world point under each pixel of ``frame`` lands in ``next_frame``'s ego view.

    Static points stay put in the world; points on a vehicle ride it rigidly (its pose change
    between the two frames). Pixels of vehicles absent from ``next_frame`` (left the road) are
    invalid; vehicles that appear only in ``next_frame`` cover no pixel of ``frame``.

    Shapes: -> flow [2, H, W] float32 (channel 0 = column, 1 = row displacement, pixels),
    valid [1, H, W] bool.
    """
    h, w = spec.image_size
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    fwd, right = spec.ego_grid()
    c, s = math.cos(frame.ego_heading), math.sin(frame.ego_heading)
    p = np.stack([frame.ego_position[0] + fwd * c - right * s, frame.ego_position[1] + fwd * s + right * c], 1)
    inst = frame.instance.ravel()
    valid = np.ones(h * w, dtype=bool)
    for uid in np.unique(inst[inst >= 0]):
        sel = inst == uid
        if uid not in next_frame.poses or uid not in frame.poses:
            valid[sel] = False
            continue
        (p0, h0), (p1, h1) = frame.poses[uid], next_frame.poses[uid]
        c0, s0, c1, s1 = math.cos(h0), math.sin(h0), math.cos(h1), math.sin(h1)
        d = p[sel] - p0
        a, b = d[:, 0] * c0 + d[:, 1] * s0, -d[:, 0] * s0 + d[:, 1] * c0  # in the vehicle's frame
        p[sel] = np.stack([p1[0] + a * c1 - b * s1, p1[1] + a * s1 + b * c1], 1)
    target = spec.world_to_pixel(p, next_frame.ego_position, next_frame.ego_heading)
    flow = np.stack([target[:, 0] - cols.ravel(), target[:, 1] - rows.ravel()]).reshape(2, h, w)
    flow[:, ~valid.reshape(h, w)] = 0.0
    return flow.astype(np.float32), valid.reshape(1, h, w)


def warp_segmentation(seg: np.ndarray, flow: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward-warp labels of frame t with its flow: the label each valid pixel predicts at t+1.

    Returns (target flat indices [M], labels [M]) for valid pixels landing inside the image.
    """
    h, w = seg.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    tc = np.rint(cols + flow[0]).astype(np.int64)
    tr = np.rint(rows + flow[1]).astype(np.int64)
    ok = valid[0] & (tc >= 0) & (tc < w) & (tr >= 0) & (tr < h)
    return (tr[ok] * w + tc[ok]), seg[ok]
