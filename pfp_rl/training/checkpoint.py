"""Training checkpoints: model, optimiser, step, config and RNG states in one file, written atomically.

A checkpoint is a plain dict saved with ``torch.save`` and read back with ``weights_only=True``
(only tensors, numbers, strings and containers: no pickled code runs on load):

=================  ==========================================================================
key                content
=================  ==========================================================================
``format``         ``"pfp_rl.checkpoint"``, ``version`` (int)
``config``         ``PFPConfig.to_dict()`` of the model
``model``          the model's ``state_dict()``
``optimizer``      the optimiser's ``state_dict()`` or None
``step``           optimisation steps done
``rng``            torch / CUDA / numpy / python RNG states (:func:`rng_state`)
``extra``          anything else the trainer needs to resume (plain types)
=================  ==========================================================================

``save_checkpoint`` writes to a temporary file in the same folder, flushes and fsyncs it, then
renames it over the target with ``os.replace``, so a crash mid-write leaves the previous file intact.

Examples:
    >>> from pfp_rl.models import build_model
    >>> model = build_model("debug")
    >>> save_checkpoint("/tmp/pfp_ckpt.pt", model=model, step=0)  # doctest: +SKIP
    >>> load_model("/tmp/pfp_ckpt.pt").config.name  # doctest: +SKIP
    'debug'
"""
from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pfp_rl.checksum import tensors_checksum
from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.models.pfp_model import PFPModel, build_model

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "load_model", "rng_state", "set_rng_state"]

FORMAT = "pfp_rl.checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that is missing, truncated, not ours, or does not fit the requested config."""


def rng_state() -> dict[str, Any]:
    """The global RNG states of torch, CUDA (if initialised), numpy and python, as plain types."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _tuples_to_lists(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(_lists_to_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"][: torch.cuda.device_count()]
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


def _tuples_to_lists(x: Any) -> Any:
    return [_tuples_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _lists_to_tuples(x: Any) -> Any:
    return tuple(_lists_to_tuples(v) for v in x) if isinstance(x, list) else x


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: PFPModel,
    optimizer: torch.optim.Optimizer | None = None,
    step: int = 0,
    config: PFPConfig | None = None,
    extra: dict[str, Any] | None = None,
    rng: bool = True,
) -> Path:
    """Write a checkpoint atomically: a temporary file, fsync, then ``os.replace`` over ``path``.

    Args:
        path: target file; its folder is created.
        model: the model (a ``DistributedDataParallel`` wrapper's ``.module``, not the wrapper).
        optimizer: its state is stored to resume training.
        step: optimisation steps done.
        config: defaults to ``model.config``.
        extra: more plain-typed state to resume (e.g. whether the perception encoder is frozen).
        rng: store the global RNG states, restored by the trainer on resume.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config = config or model.config
    state = model.state_dict()
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": config.to_dict(),
        "model": state,
        "checksum": tensors_checksum(state),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "step": int(step),
        "rng": rng_state() if rng else None,
        "extra": dict(extra or {}),
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; a checkpoint is a normal file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def check_weights(payload: dict[str, Any], *, source: str) -> None:
    """Raise a CheckpointError if the weights do not match their checksum or are not finite."""
    state = payload.get("model")
    if not isinstance(state, dict):
        raise CheckpointError(f"{source} holds no model weights; use an earlier checkpoint or retrain.")
    expected = payload.get("checksum")
    if expected is not None and tensors_checksum(state) != expected:
        raise CheckpointError(f"{source} is corrupt: its weights do not match the checksum written with them "
                              "(a damaged copy or disk). Use an earlier checkpoint or retrain.")
    bad = [name for name, t in state.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointError(f"{source} has non-finite weights (NaN or inf) in {bad[:3]}"
                              f"{f' and {len(bad) - 3} more' if len(bad) > 3 else ''}; use an earlier checkpoint.")


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable too (not possible on every platform)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, or not a pfp_rl checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"No checkpoint at {str(path)!r}. Pass the file written by `pfp-rl train` "
                              f"(RUN/checkpoints/latest.pt).")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises RuntimeError, EOFError, UnpicklingError, ... on bad files
        raise CheckpointError(
            f"Cannot read checkpoint {str(path)!r} ({path.stat().st_size} bytes): {type(error).__name__}: "
            f"{error}. The file is truncated or corrupt; use an earlier checkpoint or retrain."
        ) from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a pfp_rl checkpoint (no format={FORMAT!r} entry).")
    if payload.get("version", 0) > VERSION:
        raise CheckpointError(f"{str(path)!r} has checkpoint version {payload['version']}; this pfp_rl reads "
                              f"up to {VERSION}. Upgrade pfp_rl.")
    check_weights(payload, source=repr(str(path)))
    return payload


def checkpoint_config(payload: dict[str, Any], *, source: str = "the checkpoint") -> PFPConfig:
    """The :class:`PFPConfig` stored in a loaded checkpoint."""
    try:
        return PFPConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"The config stored in {source} is not valid for this pfp_rl: {error}") from error


WEIGHT_FREE_DECODER_OPTIONS: tuple[str, ...] = ("warp_depth", "detach_warp", "pin_segmentation", "pin_footprint",
                                                "pin_argmax", "present_depth", "depth_cast_weight", "learned_flow",
                                                "forecast_top_speed", "forecast_gain",
                                                "forecast_speed_gain", "forecast_stopped_speed", "vehicle_motion",
                                                "vehicle_top_speed")
"""Decoder options that change how the weights are used, not which weights there are."""

FINE_TUNING_MAY_CHANGE: tuple[str, ...] = ("train", "name", *(f"decoder.{o}" for o in WEIGHT_FREE_DECODER_OPTIONS))
"""What a fine-tuning run (``train(init_from=)``) may set otherwise than its checkpoint: the training part and
the :data:`WEIGHT_FREE_DECODER_OPTIONS`."""


def check_same_config(stored: PFPConfig, expected: PFPConfig, *, source: str = "the checkpoint",
                      ignore: tuple[str, ...] = ("train", "name")) -> None:
    """Raise a CheckpointError listing the fields where two configs differ, ``ignore``d parts (``"train"``) and
    fields (``"decoder.warp_depth"``) aside."""
    a, b = stored.to_dict(), expected.to_dict()
    diffs = [
        f"{part}.{field}: checkpoint {a[part][field]!r} vs requested {b[part][field]!r}"
        for part in a if part not in ignore and isinstance(a[part], dict)
        for field in a[part] if a[part][field] != b[part].get(field) and f"{part}.{field}" not in ignore
    ]
    if diffs:
        raise CheckpointError(
            f"{source} was trained with another model config ({'; '.join(diffs)}). Use the matching "
            f"--preset / config, or start a new run in another folder."
        )


def load_state(model: PFPModel, state: dict[str, torch.Tensor], *, source: str = "the checkpoint") -> None:
    """``model.load_state_dict(state)`` with a CheckpointError that names the mismatching entries."""
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise CheckpointError(f"The weights in {source} do not fit this model: {error}") from error


def load_model(
    path: str | os.PathLike, *, device: str | torch.device | None = None, config: PFPConfig | None = None,
    latent_source: str = "present",
) -> PFPModel:
    """The model stored in a checkpoint, built from the checkpoint's own config, in eval mode.

    Args:
        path: a file written by :func:`save_checkpoint`.
        device: where to put the model (default: CPU).
        config: if given, the checkpoint must have been trained with this model config
            (the ``train`` part may differ); a mismatch raises a CheckpointError.
        latent_source: ``"present"`` (inference), ``"future"`` or ``"none"``.
    """
    payload = load_checkpoint(path, map_location="cpu")
    stored = checkpoint_config(payload, source=str(path))
    if config is not None:
        check_same_config(stored, config, source=str(path))
    model = build_model(stored, latent_source=latent_source)  # type: ignore[arg-type]
    load_state(model, payload["model"], source=str(path))
    if payload["extra"].get("perception_frozen"):
        model.freeze_perception()
    return model.to(device or "cpu").eval()


PERCEPTION_CHECKPOINT = "perception.pt"
"""Written by :func:`pfp_rl.training.loop.train` in ``RUN/checkpoints/`` right after perception pre-training."""


def save_perception(path: str | os.PathLike, model: PFPModel, *, pretrain_steps: int) -> Path:
    """Write ``model`` right after perception pre-training, for :func:`load_perception` to start other runs from."""
    return save_checkpoint(path, model=model, step=0, extra={"perception_frozen": True, "pretrain_steps": pretrain_steps})


_PRETRAINED_WITH = {"present heads": "decoder.present_path", "flow estimator": "decoder.present_flow=True"}


def load_perception(model: PFPModel, path: str | os.PathLike) -> None:
    """Copy a pre-trained, frozen perception (:meth:`PFPModel.pretrained_parts`: the semantic branch, and the
    present heads and flow estimator if ``model`` has them) from the checkpoint at ``path`` into ``model``,
    and freeze it there.

    The paper's perception encoders are pre-trained once and frozen; so can ours be, for every variant
    of a study or an A/B run. Any checkpoint of a run that pre-trained perception will do, e.g.
    ``RUN/checkpoints/perception.pt``.

    Raises:
        CheckpointError: the checkpoint holds no pre-trained perception, or one that does not fit.
    """
    if not load_checkpoint(path, map_location="cpu")["extra"].get("perception_frozen"):
        raise CheckpointError(f"{path} holds no pre-trained perception (its run did not pre-train one); use the "
                              f"{PERCEPTION_CHECKPOINT} or a checkpoint of a run with train.pretrain_steps > 0.")
    source = load_model(path).pretrained_parts()
    for name, part in model.pretrained_parts().items():
        if name not in source:
            raise CheckpointError(f"{path} has no pre-trained {name}, which this model reads; pre-train perception "
                                  f"with the same {_PRETRAINED_WITH[name]}.")
        try:
            part.load_state_dict(source[name].state_dict())
        except RuntimeError as error:
            raise CheckpointError(f"The {name} in {path} does not fit this model (another perception or decoder "
                                  f"config?): {error}") from error
    model.freeze_perception()


def export_weights(source: str | os.PathLike, target: str | os.PathLike, *,
                   metres_per_pixel: float | None = None, odometry_controls: str | None = None,
                   decoder: dict[str, Any] | None = None) -> Path:
    """A weights-only copy of a training checkpoint (no optimiser, no RNG states) that loads like it,
    for shipping: ``python -c "from pfp_rl.training.checkpoint import export_weights; export_weights(A, B)"``.

    Settings that change no weight can be set on the copy: ``metres_per_pixel`` records the camera scale
    (``data.metres_per_pixel``) of a run trained before training recorded it (a checkpoint that recorded
    another one is a CheckpointError), ``odometry_controls`` (``decoder.odometry_controls``) picks which
    frame's controls the odometry reads, e.g. ``"last"`` to deploy a model trained on the next ones as a
    forecaster that knows only what has been applied, and ``decoder`` sets
    :data:`WEIGHT_FREE_DECODER_OPTIONS`, e.g. ``{"pin_footprint": True}``.
    """
    payload = load_checkpoint(source, map_location="cpu")
    model = load_model(source)
    changes: dict[str, dict[str, Any]] = {}
    if metres_per_pixel is not None:
        recorded = model.config.data.metres_per_pixel
        if recorded is not None and recorded != metres_per_pixel:
            raise CheckpointError(f"{source} recorded a camera of {recorded} m/px; it cannot be exported as "
                                  f"{metres_per_pixel} m/px.")
        changes["data"] = {"metres_per_pixel": metres_per_pixel}
    refused = sorted(set(decoder or {}) - set(WEIGHT_FREE_DECODER_OPTIONS))
    if refused:
        raise ValueError(f"export_weights sets only the decoder options that change no weight, "
                         f"{list(WEIGHT_FREE_DECODER_OPTIONS)}; "
                         f"got {refused}. Train or fine-tune (--init-from) for the others.")
    if odometry_controls is not None and "predicted" in (odometry_controls, model.config.decoder.odometry_controls) \
            and odometry_controls != model.config.decoder.odometry_controls:
        raise ValueError(f"export_weights cannot switch decoder.odometry_controls from "
                         f"{model.config.decoder.odometry_controls!r} to {odometry_controls!r}: the 'predicted' forecast "
                         f"has weights of its own. Train or fine-tune (--init-from) for it.")
    if odometry_controls is not None or decoder:
        changes["decoder"] = {**(decoder or {}), **({} if odometry_controls is None else
                                                    {"odometry_controls": odometry_controls})}
    if changes:
        model = PFPModel(model.config.replace(**changes), model.parts, model.latent_source).eval()
    extra = {k: v for k, v in payload["extra"].items() if k == "perception_frozen"}
    path = save_checkpoint(target, model=model, step=payload["step"], rng=False,
                           extra={**extra, "exported_from": str(source)})
    path.chmod(0o644)
    return path

