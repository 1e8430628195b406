"""The paper's losses (section 3.6) as TorchRL ``LossModule`` classes: :class:`PFPLoss` (``pfp_loss.py``) trains the
whole network, :class:`ConditionalImitationLoss` (``imitation_loss.py``) the control term alone on any
actor; ``terms.py`` holds the per-term tensor functions, ``batch_checks.py`` the checks of their inputs.

The names below are imported on first use.
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "PFPLoss": "pfp_rl.objectives.pfp_loss",
    "ConditionalImitationLoss": "pfp_rl.objectives.imitation_loss",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
