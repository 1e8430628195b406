"""The whole configuration: one :class:`PFPConfig` of the parts in :mod:`pfp_rl.config.parts`, with presets.

Only :func:`pfp_rl.models.build_model` reads the config tree; modules take explicit keyword
arguments, and users of a built model read :attr:`PFPModel.io <pfp_rl.models.PFPModel.io>`.

Examples:
    >>> from pfp_rl.config import PFPConfig
    >>> cfg = PFPConfig.preset("debug")
    >>> cfg.data.sequence_length == cfg.data.past_frames + cfg.data.future_frames
    True
    >>> cfg.replace(dynamics={"model": "convgru"}).dynamics.model
    'convgru'
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from pfp_rl.config.parts import (
    PRESETS,
    ControlConfig,
    DataConfig,
    DecoderConfig,
    DistributionConfig,
    DynamicsConfig,
    FutureConfig,
    LossConfig,
    PerceptionConfig,
    TrainConfig,
    require,
)
from pfp_rl.config.presets import PRESET_PARTS


@dataclass(frozen=True)
class PFPConfig:
    """The whole model, its data needs, losses and training."""

    data: DataConfig = field(default_factory=DataConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    distribution: DistributionConfig = field(default_factory=DistributionConfig)
    future: FutureConfig = field(default_factory=FutureConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    name: str = "custom"

    def __post_init__(self) -> None:
        require(not self.decoder.present_flow or self.data.past_frames >= 2,
               f"decoder.present_flow=True reads frames (t-1, t): it needs data.past_frames >= 2, got "
               f"{self.data.past_frames}.")
        require(not (self.decoder.odometry and self.decoder.odometry_controls != "next") or self.data.past_frames >= 2,
                f"decoder.odometry_controls={self.decoder.odometry_controls!r} reads frame t-1's speed and steering: "
                f"it needs data.past_frames >= 2, got {self.data.past_frames}.")
        require(self.decoder.odometry_controls != "predicted" or self.decoder.odometry,
                "decoder.odometry_controls='predicted' forecasts the controls the odometry reads: set "
                "decoder.odometry=true (with decoder.present_path='warp') too.")
        stages = len(self.perception.stage_channels)
        require(-1 <= self.decoder.present_stage < stages,
               f"decoder.present_stage must be -1 (the semantic output) or a perception stage in [0, {stages - 1}], "
               f"got {self.decoder.present_stage}.")
        h, w = self.data.image_size
        down = self.perception.downsample
        require(
            h % down == 0 and w % down == 0,
            f"data.image_size {self.data.image_size} must be divisible by the perception "
            f"downsampling {down} (2 ** len(perception.stage_channels)); pick e.g. "
            f"{(max(down, h // down * down), max(down, w // down * down))}.",
        )
        require(
            h // down >= 4 and w // down >= 4,
            f"perception features of {h // down}x{w // down} are too small for the distributions' "
            f"two stride-2 convolutions; use a larger image or fewer perception stages.",
        )

    @property
    def feature_size(self) -> tuple[int, int]:
        """(h, w) of perception and dynamics features."""
        down = self.perception.downsample
        return self.data.image_size[0] // down, self.data.image_size[1] // down

    @staticmethod
    def preset(name: str) -> PFPConfig:
        """The ``debug`` (tiny, tests), ``cpu`` (2 CPU cores, 64x64) or ``paper`` config."""
        if name not in PRESET_PARTS:
            raise ValueError(f"Unknown preset {name!r}; expected one of {PRESETS}.")
        return PFPConfig(name=name).replace(**PRESET_PARTS[name])

    def replace(self, **parts: dict[str, Any] | Any) -> PFPConfig:
        """A copy with some fields changed: ``cfg.replace(dynamics={"model": "s3d"})``."""
        changes = {}
        for key, value in parts.items():
            current = getattr(self, key)
            changes[key] = dataclasses.replace(current, **value) if isinstance(value, dict) else value
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PFPConfig:
        """Inverse of :meth:`to_dict` (lists from JSON become tuples)."""
        parts = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            if f.name == "name":
                parts["name"] = d["name"]
                continue
            part_cls = f.default_factory  # type: ignore[misc]
            known = {g.name for g in dataclasses.fields(part_cls)}
            unknown = set(d[f.name]) - known
            require(not unknown, f"Unknown fields {sorted(unknown)} in config part {f.name!r}.")
            parts[f.name] = part_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d[f.name].items()})
        return cls(**parts)


__all__ = ["PFPConfig"]
