"""Sequence sampling from expert buffers: S consecutive frames of one episode per row, optionally
balanced by steering and speed (paper, section 4.1). :class:`SequenceWindowSampler` is the torchrl
``Sampler`` of one buffer; :class:`SequenceSampler` draws batches from one or several with it.

Balancing: frames are split into equal-count bins by steering, then each steering bin into
equal-count bins by speed; a frame's weight is the product of its two bins' widths, so the sampled
density is flat over (steering, speed): rare sharp turns are seen as often as straight driving.
Ties (many frames with exactly the same value, e.g. steering 0 below 1 m/s) make zero-width bins;
such a point mass gets the width of an average bin instead of zero, so it is neither dropped nor
over-sampled.

Examples:
    >>> from pfp_rl.data.dataset import load_expert_data                        # doctest: +SKIP
    >>> buffer, manifest = load_expert_data("data/intersection")        # doctest: +SKIP
    >>> batch = SequenceSampler(buffer, sequence_length=15, batch_size=8,
    ...                         present_index=4, balanced=True, seed=0).sample()  # doctest: +SKIP
    >>> batch.batch_size, batch["pixels"].shape                          # doctest: +SKIP
    (torch.Size([8]), torch.Size([8, 15, 3, 64, 64]))
    >>> SequenceSampler(["data/intersection", "data/roundabout"], sequence_length=15,
    ...                 batch_size=8, present_index=4)()["pixels"].shape   # doctest: +SKIP
    torch.Size([8, 15, 3, 64, 64])
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.samplers import Sampler

from pfp_rl import keys


def _equal_count_bins(values: np.ndarray, n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Bin index [N] and bin width [N] of each value, for n_bins equal-count (quantile) bins."""
    if len(values) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    edges = np.quantile(values, np.linspace(0, 1, n_bins + 1))
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)
    widths = np.diff(edges)
    span = edges[-1] - edges[0]
    floor = span / n_bins if span > 0 else 1.0
    widths = np.where(widths > 0, widths, floor)  # a point mass counts as one average bin
    # Ties put unequal counts in bins; dividing by the count keeps the density flat regardless.
    counts = np.bincount(idx, minlength=n_bins).astype(np.float64)
    expected = len(values) / n_bins
    return idx, widths[idx] * expected / counts[idx]


def balancing_weights(steering: torch.Tensor, speed: torch.Tensor, *, steering_bins: int = 10,
                      speed_bins: int = 5) -> torch.Tensor:
    """Paper 4.1 sample weights from steering and speed. Shapes: [N], [N] -> [N] (sum 1)."""
    s = steering.detach().cpu().double().numpy().ravel()
    v = speed.detach().cpu().double().numpy().ravel()
    if s.shape != v.shape:
        raise ValueError(f"steering and speed must have the same length, got {s.shape} and {v.shape}.")
    bins, w_s = _equal_count_bins(s, steering_bins)
    w = np.zeros_like(s)
    for b in np.unique(bins):
        sel = bins == b
        _, w_v = _equal_count_bins(v[sel], speed_bins)
        w[sel] = w_s[sel] * w_v
    w = w / w.sum() if w.sum() > 0 else np.full_like(s, 1.0 / max(len(s), 1))
    return torch.as_tensor(w, dtype=torch.float64)


class SequenceWindowSampler(Sampler):
    """A torchrl sampler of windows of S consecutive frames of one episode.

    Frames are stored in episode order; a window starting at row i is valid when rows i and
    i + S - 1 hold the same ``"episode"``. Done flags are never rewritten. With ``balanced=True``
    each window is weighted by :func:`balancing_weights` of its present frame (row
    ``i + present_index``). ``sample(storage, batch_size)`` needs ``batch_size`` a multiple of S
    and returns the flat row indices [B * S] (row-major: B windows of S frames).
    """

    def __init__(self, sequence_length: int, *, present_index: int = 0, balanced: bool = False,
                 steering_bins: int = 10, speed_bins: int = 5, seed: int = 0) -> None:
        if not isinstance(sequence_length, int) or sequence_length < 1:
            raise ValueError(f"sequence_length must be a positive int, got {sequence_length!r}.")
        if not 0 <= present_index < sequence_length:
            raise ValueError(
                f"present_index must be in [0, sequence_length={sequence_length}), got {present_index!r}; "
                "pass T - 1 (DataConfig.present_index)."
            )
        self.sequence_length = sequence_length
        self.present_index = present_index
        self.balanced = balanced
        self.steering_bins, self.speed_bins = steering_bins, speed_bins
        self.generator = torch.Generator().manual_seed(int(seed))
        self._cache: tuple[int, torch.Tensor, torch.Tensor] | None = None

    def windows(self, storage) -> tuple[torch.Tensor, torch.Tensor]:
        """Valid window starts [M] and their sampling probabilities [M] (cached per length)."""
        n = len(storage)
        if self._cache is not None and self._cache[0] == n:
            return self._cache[1], self._cache[2]
        data = storage.get(slice(0, n))  # memmap views: only the columns read below are loaded
        episode = data.get(keys.EPISODE).reshape(-1)
        s = self.sequence_length
        if n < s:
            raise ValueError(f"The buffer holds {n} frames, fewer than sequence_length={s}.")
        starts = torch.nonzero(episode[: n - s + 1] == episode[s - 1:]).reshape(-1)
        if starts.numel() == 0:
            raise ValueError(
                f"No episode in the buffer has sequence_length={s} frames; collect longer episodes "
                "or use a shorter sequence."
            )
        if self.balanced:
            present = starts + self.present_index
            probs = balancing_weights(data.get(keys.STEERING).reshape(-1)[present],
                                      data.get(keys.SPEED).reshape(-1)[present],
                                      steering_bins=self.steering_bins, speed_bins=self.speed_bins)
        else:
            probs = torch.full((starts.numel(),), 1.0 / starts.numel(), dtype=torch.float64)
        self._cache = (n, starts, probs)
        return starts, probs

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        s = self.sequence_length
        if batch_size % s:
            raise ValueError(f"batch_size {batch_size} must be a multiple of sequence_length {s}.")
        starts, probs = self.windows(storage)
        pick = torch.multinomial(probs, batch_size // s, replacement=True, generator=self.generator)
        index = (starts[pick][:, None] + torch.arange(s)[None]).reshape(-1)
        return index, {}

    def _empty(self) -> None:
        self._cache = None

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])

    def dumps(self, path) -> None:  # stateless apart from the generator, nothing to write
        return None

    def loads(self, path) -> None:
        return None


class SequenceSampler:
    """Batches ``[B]`` of windows ``[B, S, ...]``: S consecutive frames of one episode per row, drawn from
    one or several expert datasets. The one window sampler of pfp_rl: training, evaluation, pre-training
    and imitation all draw with it. Call it (or :meth:`sample`) for a batch.

    Each row's dataset is drawn in proportion to its number of valid windows, then the window within it
    by :class:`SequenceWindowSampler` (uniform, or balanced by steering and speed).

    Args:
        sources: a replay buffer from :func:`pfp_rl.data.dataset.load_expert_data`, a dataset folder,
            a :class:`~pfp_rl.data.sources.Dataset`, or a list of them.
        sequence_length: S = T + N_f frames per row.
        batch_size: B rows per batch.
        present_index: index of the present frame inside a window (T - 1), used for balancing.
        balanced: weight windows by the paper's steering / speed balancing (section 4.1).
        seed: seeds the sampler's own generator, so its batches are reproducible whatever else draws
            random numbers; None draws from torch's global generator (training: a resumed run restores
            it, and with it the batches).

    Shapes: a batch is a TensorDict of batch size [B] whose entries are [B, S, ...] (e.g. ``"pixels"``
    [B, S, 3, H, W], ``"command"`` [B, S]); ``"index"`` [B, S] holds each frame's row in its dataset's
    storage, as torchrl's replay buffers write it.
    """

    def __init__(self, sources, *, sequence_length: int, batch_size: int, present_index: int = 0,
                 balanced: bool = True, seed: int | None = None, steering_bins: int = 10,
                 speed_bins: int = 5) -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}.")
        self.storages, names = _storages(sources)
        self.sequence_length, self.batch_size = sequence_length, batch_size
        self.samplers = [SequenceWindowSampler(sequence_length, present_index=present_index, balanced=balanced,
                                               steering_bins=steering_bins, speed_bins=speed_bins)
                         for _ in self.storages]
        counts = []
        for storage, sampler in zip(self.storages, self.samplers):
            try:
                counts.append(len(sampler.windows(storage)[0]))
            except ValueError:  # no episode long enough in this one; another may have some
                counts.append(0)
        if sum(counts) == 0:
            raise ValueError(
                f"No episode in {names} has {sequence_length} consecutive frames; collect longer episodes "
                "or use a config with fewer past/future frames."
            )
        self.weights = torch.tensor(counts, dtype=torch.float64)
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))

    def sample(self) -> TensorDictBase:
        s, g = self.sequence_length, self.generator
        which = torch.multinomial(self.weights, self.batch_size, replacement=True, generator=g)
        parts = []
        for d, (storage, sampler) in enumerate(zip(self.storages, self.samplers)):
            n = int((which == d).sum())
            if n == 0:
                continue
            sampler.generator.manual_seed(int(torch.randint(0, 2**62, (), generator=g)))
            index, _ = sampler.sample(storage, n * s)
            window = storage.get(index).reshape(n, s).set("index", index.reshape(n, s))
            parts.append(flows_into_frames(window, storage.get((index.view(n, s)[:, 0] - 1).clamp_min(0))))
        batch = torch.cat(parts) if len(parts) > 1 else parts[0]
        batch.batch_size = torch.Size([self.batch_size])
        return batch.clone()

    __call__ = sample

    def __iter__(self):
        while True:
            yield self.sample()


def flows_into_frames(window: TensorDictBase, before: TensorDictBase) -> TensorDictBase:
    """Give each frame of ``window`` the flow that leads *to* it, in place, and return it.

    A stored row holds the flow of the env step that leaves its frame (row s: s -> s+1, as
    :func:`pfp_rl.envs.highway.frames_from_transitions` writes it). A sampled frame s gets the flow
    into it instead (s-1 -> s, on frame s-1's pixels), as a perception at s sees it from frames s-1
    and s: the present frame's flow is then known at the present, so *Repeat frame*'s flow does not
    see the next frame, and a future frame's flow is the step that reaches it. The first frame takes
    the flow of the row before the window (``before``), invalid where that row is another episode's.

    Shapes:
        window [n, S] (rows of one storage, with ``"index"``), before [n] (the rows ``index[:, 0] - 1``,
        clamped at 0) -> window [n, S]
    """
    same = (window.get("index")[:, 0] > 0) & (before.get(keys.EPISODE).reshape(-1)
                                               == window.get(keys.EPISODE)[:, 0].reshape(-1))
    for key in (keys.FLOW, keys.FLOW_VALID):
        stored, first = window.get(key), before.get(key)
        first = torch.where(same.view(-1, *([1] * (first.dim() - 1))), first, torch.zeros_like(first))
        window.set(key, torch.cat([first[:, None], stored[:, :-1]], 1))
    return window


def _storages(sources) -> tuple[list, list[str]]:
    """The torchrl storages of ``sources`` (see :class:`SequenceSampler`) and names for messages."""
    if isinstance(sources, (str, os.PathLike)) or hasattr(sources, "storage"):
        sources = [sources]
    storages, names = [], []
    for source in sources:
        if isinstance(source, (str, os.PathLike)):
            from pfp_rl.data.dataset import load_expert_data

            source, _ = load_expert_data(source)
        if not hasattr(source, "storage"):
            raise TypeError(f"SequenceSampler reads replay buffers, dataset folders or Datasets; got "
                            f"{type(source).__name__}.")
        storages.append(source.storage)
        names.append(str(getattr(source, "path", type(source).__name__)))
    if not storages:
        raise ValueError("No dataset given; pass at least one folder written by `pfp-rl collect`.")
    return storages, names


__all__ = ["SequenceSampler", "SequenceWindowSampler", "balancing_weights", "flows_into_frames"]
