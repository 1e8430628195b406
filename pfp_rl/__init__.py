"""pfp_rl: probabilistic future prediction for driving (Hu et al., ECCV 2020) in TorchRL."""
from __future__ import annotations

from pfp_rl.config import PFPConfig

__all__ = ["PFPConfig"]
__version__ = "0.1.0"
