"""Evaluation: the paper's metrics (:mod:`~pfp_rl.evaluation.metrics`) and baselines (Repeat frame, constant
motion: :mod:`~pfp_rl.evaluation.baselines`), the paper's tables (:mod:`~pfp_rl.evaluation.evaluate`), pictures of sampled futures
(:mod:`~pfp_rl.evaluation.pictures`, with one class :mod:`~pfp_rl.evaluation.palette` and labelled GIFs,
:mod:`~pfp_rl.evaluation.video`) and closed-loop driving in highway-env (:mod:`~pfp_rl.evaluation.drive`).

The names below are imported on first use, so ``import pfp_rl.evaluation`` loads neither matplotlib nor
highway-env until a name needs them.

Examples:
    >>> from pfp_rl.evaluation import evaluate_checkpoint, visualize   # doctest: +SKIP
    >>> from pfp_rl.evaluation.drive import drive                      # doctest: +SKIP

A name is never exported where a submodule has it (``drive``, ``evaluate``, ``metrics``): importing the submodule would
replace the package's attribute with the module.
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "evaluate_checkpoint": "pfp_rl.evaluation.evaluate",
    "repeat_frame": "pfp_rl.evaluation.baselines",
    "constant_motion": "pfp_rl.evaluation.baselines",
    "m_perception": "pfp_rl.evaluation.metrics",
    "visualize": "pfp_rl.evaluation.pictures",
    "colour_classes": "pfp_rl.evaluation.palette",
    "legend_handles": "pfp_rl.evaluation.palette",
    "write_gif": "pfp_rl.evaluation.video",
    "format_table": "pfp_rl.evaluation.drive",
    "EpisodeResult": "pfp_rl.evaluation.drive",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
