"""Configuration: :class:`PFPConfig` (``pfp_config.py``) of one frozen dataclass per part (``parts.py``),
and the presets as data (``presets.py``, which imports nothing of pfp_rl).

The names below are imported on first use.

Examples:
    >>> from pfp_rl.config import PFPConfig, PRESETS
    >>> PRESETS
    ('debug', 'cpu', 'paper')
    >>> PFPConfig.preset("cpu").data.image_size
    (64, 64)
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_PARTS = ("DataConfig", "PerceptionConfig", "DynamicsConfig", "DistributionConfig", "FutureConfig", "DecoderConfig",
          "ControlConfig", "LossConfig", "TrainConfig", "PRESETS", "TEMPORAL_MODELS", "TEMPORAL_BLOCK_ABLATIONS")
_EXPORTS: dict[str, str] = {
    "PFPConfig": "pfp_rl.config.pfp_config",
    **{name: "pfp_rl.config.parts" for name in _PARTS},
    "PRESET_PARTS": "pfp_rl.config.presets",
    "EGO_CLASS": "pfp_rl.config.presets",
    "SHIPPED_DECODER_SWITCHES": "pfp_rl.config.presets",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
