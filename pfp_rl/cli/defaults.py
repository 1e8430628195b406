"""What ``eval``, ``visualize`` and ``drive`` use when a fresh install is given no checkpoint or data.

The checkpoint is the one the study shipped in ``pfp_rl/assets/``; the data is a few held-out expert
episodes collected on the spot, at the checkpoint's resolution, on seeds no study or demo trains on.
"""
from __future__ import annotations

from pathlib import Path

FRESH_SEED = 900_000
"""First seed of the episodes collected when no data is given (far from training seeds)."""


def checkpoint_or_default(checkpoint: str | None, role: str = "model") -> str:
    """``checkpoint``, else the shipped default (``role`` "model", "policy" or "planner"), announced on stdout."""
    if checkpoint:
        return checkpoint
    from pfp_rl.study.run import default_checkpoint

    path = default_checkpoint(role)
    print(f"using the shipped {role} checkpoint {path} (pass --checkpoint to use your own)")
    return str(path)


def data_or_fresh(data: list[str] | None, checkpoint: str, out: Path, *, scenario: str = "intersection",
                  episodes: int = 2) -> list[str]:
    """``data``, else ``episodes`` expert episodes of ``scenario`` collected into ``out/data/<scenario>``."""
    if data:
        return list(data)
    from pfp_rl.config.pfp_config import PFPConfig
    from pfp_rl.data.dataset import MANIFEST, collect_until, read_manifest
    from pfp_rl.training.checkpoint import load_checkpoint

    config = PFPConfig.from_dict(load_checkpoint(checkpoint)["config"])
    path = out / "data" / scenario
    if not (path / MANIFEST).exists() or read_manifest(path)["episodes"] < episodes:
        print(f"no --data given: collecting {episodes} held-out {scenario} episodes into {path}")
        collect_until(path, scenario, episodes, seed=FRESH_SEED, image_size=tuple(config.data.image_size),
                      frame_rate=config.data.frame_rate, metres_per_pixel=config.data.metres_per_pixel)
    return [str(path)]
