"""The study: the paper's tables reproduced on highway-env. :mod:`~pfp_rl.study.run` collects, trains
each variant of :mod:`~pfp_rl.study.variants` and evaluates it; :mod:`~pfp_rl.study.tables` and
:mod:`~pfp_rl.study.report` render ``RESULTS.md``; :mod:`~pfp_rl.study.outputs` drives, draws and ships
checkpoints; :mod:`~pfp_rl.study.settings` holds what they share, :mod:`~pfp_rl.study.machine` records the
machine a measurement ran on. :mod:`~pfp_rl.study.demo` is the README's first command: the study in ten
minutes.

The names below are imported on first use.

Examples:
    >>> from pfp_rl.study import StudySettings, run_study   # doctest: +SKIP
    >>> run_study(StudySettings.smoke(), out="runs/study-quick")   # doctest: +SKIP
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "run_study": "pfp_rl.study.run",
    "load_results": "pfp_rl.study.run",
    "default_checkpoint": "pfp_rl.study.run",
    "StudySettings": "pfp_rl.study.settings",
    "study_variants": "pfp_rl.study.variants",
    "Variant": "pfp_rl.study.variants",
    "run_demo": "pfp_rl.study.demo",
    "machine_info": "pfp_rl.study.machine",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
