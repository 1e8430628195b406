"""The network: its parts (one ``nn.Module`` per file: perception, temporal, dynamics, distributions, future,
decoders, control, layers; the present-frame path: present_path, rigid_flow, flow_estimator), the
TensorDict stages around them (``stages.py``), and :class:`PFPModel`, which wires them once
(``pfp_model.py``).

The names below are imported on first use.

Examples:
    >>> from pfp_rl.models import build_model
    >>> model = build_model("debug")
    >>> model.io.data.image_size, model.io.data.past_frames
    ((32, 32), 3)
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "PFPModel": "pfp_rl.models.pfp_model",
    "ModelIO": "pfp_rl.models.pfp_model",
    "build_model": "pfp_rl.models.pfp_model",
    "build_parts": "pfp_rl.models.pfp_model",
    "parameter_counts": "pfp_rl.models.pfp_model",
    "check_model_input": "pfp_rl.models.pfp_model",
    "LatentSampler": "pfp_rl.models.stages",
    "LATENT_SOURCES": "pfp_rl.models.stages",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
