"""Expert datasets opened for a model config: :func:`open_datasets` loads the folders written by
:func:`pfp_rl.data.dataset.collect_expert_data` (one scenario per folder) and checks resolution, label
classes, frame rate, camera scale, commands and episode length against the config (training records the
scale first, :func:`with_camera_scale`); training draws from them with
:class:`~pfp_rl.data.sampling.SequenceSampler`, and :func:`fixed_batches` draws a reproducible held-out
set for evaluation.

Training's sampler draws from torch's global RNG, which the trainer reseeds per step: batches depend
only on ``(seed, rank, step)``, so a resumed run sees the same data.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import torch
from tensordict import TensorDictBase

from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.data.sampling import SequenceSampler

__all__ = ["Dataset", "open_datasets", "check_dataset", "dataset_paths", "fixed_batches", "iter_fixed_batches",
           "camera_scale", "with_camera_scale"]

Paths = str | os.PathLike | Sequence[str | os.PathLike]


@dataclass
class Dataset:
    """One loaded dataset: its folder, manifest and torchrl storage."""

    path: Path
    manifest: dict
    storage: object


def check_dataset(manifest: dict, config: PFPConfig, *, path: str = "the dataset",
                  sequence_length: int | None = None, check_scale: bool = True) -> None:
    """Raise a ValueError saying what to change when a dataset cannot train or test ``config``
    (with windows of ``sequence_length`` frames, default ``S = T + N_f``). ``check_scale=False`` accepts
    another camera scale than the config's ``data.metres_per_pixel``, to measure what that costs."""
    data = config.data
    needed = sequence_length or data.sequence_length
    size = tuple(manifest.get("image_size", ()))
    if size != tuple(data.image_size):
        raise ValueError(
            f"{path} was collected at {size[0]}x{size[1]} pixels but the config ({config.name!r}) expects "
            f"{data.image_size[0]}x{data.image_size[1]}. Collect with `pfp-rl collect --resolution "
            f"{data.image_size[0]}x{data.image_size[1]}` or use a preset of that resolution."
            if len(size) == 2 else f"{path}'s manifest has no valid image_size ({size!r}); re-collect it.")
    classes = manifest.get("classes", [])
    if len(classes) != data.num_classes:
        raise ValueError(
            f"{path} has {len(classes)} segmentation classes {classes} but the config expects "
            f"data.num_classes={data.num_classes}; set num_classes={len(classes)} or re-collect the data."
        )
    rate = manifest.get("frame_rate")
    if rate != data.frame_rate:
        raise ValueError(
            f"{path} was collected at {rate} Hz but the config ({config.name!r}) steps at data.frame_rate = "
            f"{data.frame_rate} Hz, so its horizons would mean other times. Collect with `pfp-rl collect "
            f"--frame-rate {data.frame_rate}`, or train a config with data.frame_rate={rate}."
        )
    scale = manifest.get("metres_per_pixel")
    if check_scale and data.metres_per_pixel is not None and not _same_scale(scale, data.metres_per_pixel):
        raise ValueError(
            f"{path} was collected at {scale} m/px but the model ({config.name!r}) learnt from a camera of "
            f"data.metres_per_pixel = {data.metres_per_pixel} m/px; its flows and odometry are in pixels of "
            f"that camera. Collect with `pfp-rl collect --metres-per-pixel {data.metres_per_pixel}`."
        )
    commands = manifest.get("commands", [])
    if len(commands) > data.num_commands:
        raise ValueError(
            f"{path} uses {len(commands)} commands {commands} but the config's control head has "
            f"data.num_commands={data.num_commands} branches; set num_commands={len(commands)}."
        )
    if manifest.get("frames", 0) == 0:
        raise ValueError(f"{path} holds no frames; collect some episodes first (`pfp-rl collect`).")
    longest = max(manifest.get("episode_lengths") or [0])
    if longest < needed:
        what = (f"S = past_frames + future_frames = {data.past_frames} + {data.future_frames} = {needed}"
                if sequence_length is None else f"{needed}")
        raise ValueError(
            f"The longest episode in {path} has {longest} frames, but the config needs sequences of "
            f"{what} frames; collect longer episodes (--duration) or shorten the horizon."
        )


def _same_scale(a: float | None, b: float) -> bool:
    return a is not None and abs(a - b) <= 1e-6 * b


def dataset_paths(paths: Paths) -> list[Path]:
    """One folder or several as a list of paths; a ValueError for none."""
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not paths:
        raise ValueError("No dataset given; pass at least one folder written by `pfp-rl collect`.")
    return [Path(p) for p in paths]


def _scales(paths: Paths) -> dict[str, float | None]:
    """Each dataset's metres per pixel, from its manifest."""
    from pfp_rl.data.dataset import read_manifest

    return {str(path): read_manifest(path).get("metres_per_pixel") for path in dataset_paths(paths)}


def _shared(scales: dict[str, float | None]) -> float | None:
    distinct = set(scales.values())
    return distinct.pop() if len(distinct) == 1 else None


def camera_scale(paths: Paths) -> float | None:
    """The metres per pixel all the datasets at ``paths`` share, or None when they differ.

    Examples:
        >>> camera_scale([])
        Traceback (most recent call last):
        ...
        ValueError: No dataset given; pass at least one folder written by `pfp-rl collect`.
    """
    return _shared(_scales(paths))


def with_camera_scale(config: PFPConfig, paths: Paths) -> PFPConfig:
    """``config`` with ``data.metres_per_pixel`` recorded from the training data at ``paths``, unless it is set.

    Data of several scales leave it unrecorded (None), which a model with the odometry map cannot learn
    from: its map turns speed into pixels of one camera, so that is a ValueError.
    """
    if config.data.metres_per_pixel is not None:
        return config
    scales = _scales(paths)
    scale = _shared(scales)
    if scale is None and config.decoder.odometry:
        raise ValueError(
            f"The training data mix camera scales ({scales}, metres per pixel), but decoder.odometry turns "
            f"speed into pixels of one camera. Collect every scenario at one scale (`pfp-rl collect "
            f"--metres-per-pixel M`), or set decoder.odometry=false."
        )
    return config.replace(data={"metres_per_pixel": scale})


def open_datasets(paths: Paths, config: PFPConfig, *, sequence_length: int | None = None,
                  check_scale: bool = True) -> list[Dataset]:
    """Load and check each dataset folder (one path or several) for windows of ``sequence_length``
    frames (default ``S = T + N_f``); ``check_scale`` as in :func:`check_dataset`."""
    from pfp_rl.data.dataset import load_expert_data

    datasets = []
    for path in dataset_paths(paths):
        buffer, manifest = load_expert_data(path)
        check_dataset(manifest, config, path=str(path), sequence_length=sequence_length, check_scale=check_scale)
        datasets.append(Dataset(path, manifest, buffer.storage))
    return datasets


def fixed_batches(paths: Paths | list[Dataset], config: PFPConfig, *, sequences: int, batch_size: int,
                  seed: int = 1234, balanced: bool = False, check_scale: bool = True) -> list[TensorDictBase]:
    """A reproducible list of ``ceil(sequences / batch_size)`` evaluation batches (uniform windows);
    ``check_scale`` as in :func:`check_dataset`."""
    return list(iter_fixed_batches(paths, config, sequences=sequences, batch_size=batch_size, seed=seed,
                                   balanced=balanced, check_scale=check_scale))


def iter_fixed_batches(paths: Paths | list[Dataset], config: PFPConfig, *, sequences: int, batch_size: int,
                       seed: int = 1234, balanced: bool = False, check_scale: bool = True) -> Iterator[TensorDictBase]:
    """:func:`fixed_batches` one batch at a time, the same batches, without holding them all (8192 windows of
    the ``cpu`` preset are 12.6 GB). Torch's global RNG is the caller's between batches."""
    datasets = paths if isinstance(paths, list) and paths and isinstance(paths[0], Dataset) else \
        open_datasets(paths, config, check_scale=check_scale)  # type: ignore[arg-type]
    source = SequenceSampler(datasets, sequence_length=config.data.sequence_length, batch_size=batch_size,
                             present_index=config.data.present_index, balanced=balanced)
    outer = torch.get_rng_state()
    torch.manual_seed(seed)
    inner = torch.get_rng_state()
    torch.set_rng_state(outer)
    remaining = sequences
    while remaining > 0:
        outer = torch.get_rng_state()
        torch.set_rng_state(inner)
        try:
            batch = source()
        finally:
            inner = torch.get_rng_state()
            torch.set_rng_state(outer)
        yield batch[: min(remaining, batch_size)]
        remaining -= batch_size
