"""Expert driving data: collection into torchrl replay buffers on disk and reloading them
(:mod:`~pfp_rl.data.dataset`, on :mod:`~pfp_rl.data.reserved_storage`), sequence windows drawn from them
(:mod:`~pfp_rl.data.sampling`), the training sources that mix several datasets
(:mod:`~pfp_rl.data.sources`), and random batches shaped like them for tests and benchmarks
(:mod:`~pfp_rl.data.synthetic`).

The names below are imported on first use, so ``import pfp_rl.data`` stays light.

Examples:
    >>> from pfp_rl.data import collect_expert_data, load_expert_data, SequenceSampler   # doctest: +SKIP
"""
from __future__ import annotations

from pfp_rl.lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "collect_expert_data": "pfp_rl.data.dataset",
    "collect_episode": "pfp_rl.data.dataset",
    "load_expert_data": "pfp_rl.data.dataset",
    "read_manifest": "pfp_rl.data.dataset",
    "DatasetLock": "pfp_rl.data.dataset",
    "SequenceSampler": "pfp_rl.data.sampling",
    "SequenceWindowSampler": "pfp_rl.data.sampling",
    "balancing_weights": "pfp_rl.data.sampling",
    "ReservedMemmapStorage": "pfp_rl.data.reserved_storage",
    "random_batch": "pfp_rl.data.synthetic",
    "random_sampler": "pfp_rl.data.synthetic",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
