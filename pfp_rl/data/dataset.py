"""Expert driving data: collection into a torchrl replay buffer on disk, and reloading it.

A dataset is a folder with ``manifest.json`` (scenario, seeds, frame rate, resolution, label
classes, counts) and ``storage/``, a torchrl ``LazyMemmapStorage``. Rows are frames in episode
order; each row holds frame t's observation and labels, its flow to t+1, the controls applied over
its ticks and ``("next", "done" | "terminated" | "truncated" | "reward")`` of the transition that
leaves it (see :func:`pfp_rl.envs.highway.frames_from_transitions`); the next frame is the next row
of the same ``"episode"``. The last frame of an episode has ``("next", "done")`` True and all flow
invalid only if the episode's last transition had no next frame (never here: the env emits it).

Episodes are written as soon as they finish (storage first, then the manifest), so an interrupted
collection keeps every completed episode; the manifest's frame count is authoritative on reload. The
manifest holds a SHA-256 of each episode's stored content (``episode_checksums``), verified on every
load, and the storage's disk blocks are reserved when its files are created, so a disk that fills up
during a collection raises an ``OSError`` instead of crashing the writer
(:mod:`pfp_rl.data.reserved_storage`).

Examples:
    >>> from pfp_rl.data.dataset import collect_expert_data, load_expert_data   # doctest: +SKIP
    >>> collect_expert_data("data/demo", "intersection", episodes=2, image_size=(32, 32))  # doctest: +SKIP
    >>> buffer, manifest = load_expert_data("data/demo")                 # doctest: +SKIP
"""
from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer
from tqdm.auto import tqdm

from pfp_rl import keys
from pfp_rl.checksum import tensors_checksum
from pfp_rl.data.reserved_storage import ReservedMemmapStorage, reserve_files
from pfp_rl.envs.bev import CLASSES
from pfp_rl.envs.expert import COMMANDS
from pfp_rl.envs.highway import frames_from_transitions, make_highway_env
from pfp_rl.envs.scenarios import get_scenario, make_gym_env, time_limit_frames
from pfp_rl.policies.dagger import DaggerSettings, frames_bound

MANIFEST = "manifest.json"
STORAGE = "storage"
FORMAT_VERSION = 1


def _episode_limit(scenario: str, frame_rate: int, duration: float | None) -> int:
    if duration is None:
        env = make_gym_env(scenario, frame_rate=frame_rate)
        limit = time_limit_frames(env, frame_rate)
        env.close()
        return limit
    return int(math.ceil(duration * frame_rate))


def collect_episode(scenario: str, seed: int, *, image_size: tuple[int, int] = (64, 64),
                    metres_per_pixel: float | None = None, frame_rate: int = 5,
                    duration: float | None = None, command: int | str | None = None) -> TensorDict:
    """One expert episode as frames [T] (the stored layout, without ``"episode"``)."""
    torch.set_num_threads(1)  # workers run side by side; torch threads would only contend
    env = make_highway_env(scenario, image_size=image_size, metres_per_pixel=metres_per_pixel,
                           frame_rate=frame_rate, seed=seed, expert=True, command=command, duration=duration)
    limit = _episode_limit(scenario, frame_rate, duration)
    frames = frames_from_transitions(env.rollout(limit, break_when_any_done=True))
    # An episode cut by our cap, not by the env, still ends: mark it truncated, as torchrl does.
    if not bool(frames.get((keys.NEXT, keys.DONE))[-1]):
        frames.get((keys.NEXT, keys.TRUNCATED))[-1] = True
        frames.get((keys.NEXT, keys.DONE))[-1] = True
    env.close()
    return frames


def _collect_worker(job: tuple) -> list[TensorDict]:
    """The episodes to store for one seed: the expert's episode, or a DAgger episode's take-overs."""
    scenario, seed, kwargs, dagger = job
    if dagger is None:
        return [collect_episode(scenario, seed, **kwargs)]
    from pfp_rl.policies.dagger import collect_dagger_episode  # the policy's model, only where it drives

    return collect_dagger_episode(scenario, seed, settings=dagger, **kwargs)


def _write_manifest(path: Path, manifest: dict) -> None:
    tmp = path / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path / MANIFEST)  # atomic: a crash leaves the old or the new manifest


LOCK = ".writer.lock"
"""Held by the one ``collect`` writing a dataset; holds the writer's pid."""


class DatasetLock:
    """One writer per dataset folder: ``PATH/.writer.lock`` created exclusively, holding the writer's pid.

    A second writer is refused with the first one's pid; a lock whose process is gone (a crash, a kill -9)
    is reported as stale with the command that clears it. Use as a context manager.
    """

    def __init__(self, path: Path) -> None:
        self.file = Path(path) / LOCK

    def __enter__(self) -> DatasetLock:
        try:
            fd = os.open(self.file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            text = self.file.read_text().strip() if self.file.exists() else ""
            pid = int(text) if text.isdigit() else None
            if pid is not None and _running(pid):
                raise ValueError(f"{str(self.file.parent)!r} is being written by another `pfp-rl collect` (pid {pid}); "
                                 "wait for it to finish, or collect into another --out.") from None
            raise ValueError(f"{str(self.file.parent)!r} has a stale writer lock (pid {pid or '?'} is not running: it "
                             f"crashed or was killed). Its finished episodes are safe; remove the lock with "
                             f"`rm {self.file}` and run again to continue.") from None
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return self

    def __exit__(self, *exc) -> None:
        self.file.unlink(missing_ok=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


MANIFEST_KEYS = ("scenario", "frame_rate", "image_size", "classes", "episodes", "frames", "seeds",
                 "episode_lengths", "capacity")


def read_manifest(path: Path) -> dict:
    """The manifest of the dataset folder ``path``, checked: valid JSON, an object, with every key a loader
    needs and consistent counts; a ValueError naming the file and what is wrong otherwise."""
    file = Path(path) / MANIFEST
    if not file.exists():
        raise FileNotFoundError(f"No expert dataset at {str(path)!r}: {MANIFEST} is missing. "
                                "Collect one with `pfp-rl collect --out PATH`.")
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{file} is not valid JSON ({error}); the dataset's manifest is damaged. Re-collect it.") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{file} holds a JSON {type(manifest).__name__}, not the manifest object `pfp-rl collect` "
                         "writes. Re-collect it.")
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise ValueError(f"{file} lacks {missing}; it was not written by `pfp-rl collect` or is damaged. Re-collect it.")
    lengths = manifest["episode_lengths"]
    if not isinstance(lengths, list) or sum(lengths) != manifest["frames"] or len(lengths) != manifest["episodes"]:
        raise ValueError(f"{file} is inconsistent: {manifest['episodes']} episodes and {manifest['frames']} frames, "
                         f"but episode_lengths sum to {sum(lengths) if isinstance(lengths, list) else '?'} over "
                         f"{len(lengths) if isinstance(lengths, list) else '?'} episodes. Re-collect it.")
    checksums = manifest.setdefault("episode_checksums", [None] * len(lengths))  # None: collected before checksums
    if not isinstance(checksums, list) or len(checksums) != len(lengths):
        raise ValueError(f"{file} is inconsistent: {len(lengths)} episodes but "
                         f"{len(checksums) if isinstance(checksums, list) else 'no list of'} episode checksums. "
                         "Re-collect it.")
    return manifest


def episode_checksum(storage, start: int, length: int) -> str:
    """SHA-256 of the stored rows ``start .. start + length - 1`` (one episode), every key and byte."""
    rows = storage.get(torch.arange(start, start + length))
    return tensors_checksum({".".join(key) if isinstance(key, tuple) else key: value for key, value in
                             rows.items(include_nested=True, leaves_only=True)})


def _check_checksums(path: Path, storage, manifest: dict) -> None:
    """Raise if an episode's stored content differs from the checksum written when it was collected."""
    bad, start = [], 0
    for episode, (length, expected) in enumerate(zip(manifest["episode_lengths"], manifest["episode_checksums"])):
        if expected is not None and episode_checksum(storage, start, length) != expected:
            bad.append(episode)
        start += length
    if bad:
        raise ValueError(f"The buffer at {str(path)!r} is damaged: the content of episode(s) {bad[:10]}"
                         f"{f' and {len(bad) - 10} more' if len(bad) > 10 else ''} differs from the checksum written "
                         "when they were collected (a damaged copy or disk). Re-collect it.")


def _check_output_path(path: Path) -> dict | None:
    """The existing manifest if ``path`` is one of our datasets, None if it is new or empty."""
    if not path.exists():
        return None
    if not path.is_dir():
        raise ValueError(f"Output path {str(path)!r} exists and is a file; expected a dataset folder. "
                         "Pass a new or empty folder, or an existing dataset to append to.")
    if (path / MANIFEST).exists():
        return read_manifest(path)
    if any(p.name != LOCK for p in path.iterdir()):
        raise ValueError(f"Output path {str(path)!r} exists and holds something else (no {MANIFEST}); "
                         "pass a new or empty folder, or an existing dataset to append to.")
    return None


def _open_storage(path: Path, capacity: int, frames: int) -> ReservedMemmapStorage:
    storage = ReservedMemmapStorage(capacity, scratch_dir=path / STORAGE, existsok=True)
    if frames:
        _check_files(path / STORAGE)  # before loading: opening a memmap extends a short file with zeros
        storage.loads(path / STORAGE)
        storage.forget_after(frames)  # the manifest is authoritative: drop a half-written last episode
    return storage


def _check_files(folder: Path) -> None:
    """Raise if a memmap file is missing or shorter than its tensor (a copy cut short, a full disk), from
    the shapes and dtypes in the storage's ``meta.json`` files, without opening the memmaps: opening one
    would silently extend a short file with zeros, and the next load would find nothing wrong."""
    def refuse(problem: str) -> ValueError:
        return ValueError(f"The buffer at {str(folder)!r} is missing or truncated ({problem}); its files do not "
                          "hold what was written. Re-collect it, or delete the folder.")

    metas = sorted(folder.rglob("meta.json"))
    if not metas:
        raise refuse(f"no meta.json under {folder}")
    for meta_file in metas:
        for key, meta in json.loads(meta_file.read_text()).items():
            if not isinstance(meta, dict) or "shape" not in meta or "dtype" not in meta:
                continue
            dtype = getattr(torch, meta["dtype"].removeprefix("torch."))
            expected = math.prod(meta["shape"]) * torch.empty((), dtype=dtype).element_size()
            file = meta_file.parent / f"{key}.memmap"
            size = file.stat().st_size if file.exists() else 0
            if size < expected:
                raise refuse(f"{key}: file {file} has {size} bytes, expected {expected}")


BYTES_PER_PIXEL = 32
"""Stored bytes per pixel of a frame, rounded up: pixels 3, segmentation 8, depth 4 + 1, flow 8 + 1."""


def _check_free_space(path: Path, settings: dict, *, new_frames: int, copied_frames: int) -> None:
    """Refuse, before any work, a collection the disk cannot hold: a memmap written on a full disk
    crashes the process (SIGBUS) instead of raising."""
    h, w = settings["image_size"]
    need = (new_frames + copied_frames) * (h * w * BYTES_PER_PIXEL + 1024)
    free = shutil.disk_usage(path).free
    if need > free:
        raise ValueError(f"Collecting into {str(path)!r} needs about {need / 1e6:.0f} MB and its disk has "
                         f"{free / 1e6:.0f} MB free; free some space, collect fewer or shorter episodes, or use "
                         "another --out.")


def _grow(path: Path, storage: ReservedMemmapStorage, frames: int, capacity: int) -> ReservedMemmapStorage:
    """Copy the storage into a larger one (a LazyMemmapStorage has a fixed size)."""
    tmp = path / (STORAGE + ".grow")
    shutil.rmtree(tmp, ignore_errors=True)
    bigger = ReservedMemmapStorage(capacity, scratch_dir=tmp, existsok=True)
    bigger.set(torch.arange(frames), storage.get(torch.arange(frames)))
    bigger.dumps(tmp)
    shutil.rmtree(path / STORAGE)
    os.replace(tmp, path / STORAGE)
    return _open_storage(path, capacity, frames)


def collect_expert_data(
    path: str | os.PathLike,
    scenario: str,
    episodes: int,
    *,
    seed: int | None = None,
    image_size: tuple[int, int] = (64, 64),
    metres_per_pixel: float | None = None,
    frame_rate: int = 5,
    duration: float | None = None,
    workers: int = 1,
    progress: bool = True,
    dagger: DaggerSettings | None = None,
) -> tuple[TensorDictReplayBuffer, dict]:
    """Collect ``episodes`` expert episodes into the dataset at ``path`` (created or appended to).

    Episode k of this call uses seed ``seed + k`` (default: 0 for a new dataset, one past the
    largest seed already collected when appending). ``workers`` processes run episodes in
    parallel; episodes are written in seed order, so the data do not depend on ``workers``.
    With ``dagger`` an imitation policy drives and the expert takes over now and then; each take-over
    is one stored episode (:mod:`pfp_rl.policies.dagger`), and the manifest records the settings.
    Returns the buffer and the manifest, as :func:`load_expert_data` does.
    """
    get_scenario(scenario)
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}.")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}.")
    path = Path(path)
    mpp = metres_per_pixel or get_scenario(scenario).metres_per_pixel
    settings = {"scenario": scenario, "frame_rate": frame_rate, "image_size": list(image_size),
                "metres_per_pixel": mpp, "dagger": None if dagger is None else dagger.manifest()}
    _existing_manifest(path, settings)
    # Validates the frame rate against the scenario (and a DAgger policy) before any work starts.
    limit = _episode_limit(scenario, frame_rate, duration)
    per_episode = limit + 1 if dagger is None else frames_bound(dagger, limit, dagger.check(image_size, frame_rate))
    path.mkdir(parents=True, exist_ok=True)
    with DatasetLock(path):
        _collect_into(path, _existing_manifest(path, settings), settings, scenario, episodes, seed=seed,
                      per_episode=per_episode, duration=duration, workers=workers, progress=progress, dagger=dagger)
    return load_expert_data(path)


def collect_until(path: str | os.PathLike, scenario: str, episodes: int, *, seed: int | None = None,
                  **collect_kwargs) -> dict:
    """The dataset at ``path`` with at least ``episodes`` episodes: collects only the missing ones
    (continuing after the largest seed already there, or from ``seed`` for a new dataset), so a run killed
    halfway resumes where it stopped. ``collect_kwargs`` go to :func:`collect_expert_data`. Returns the
    manifest.
    """
    path = Path(path)
    manifest = read_manifest(path) if (path / MANIFEST).exists() else None
    have = manifest["episodes"] if manifest else 0
    if have >= episodes:
        return manifest
    return collect_expert_data(path, scenario, episodes - have, seed=None if have else seed, **collect_kwargs)[1]


def _existing_manifest(path: Path, settings: dict) -> dict | None:
    """The manifest of the dataset at ``path`` (None if new), refused if its settings differ."""
    old = _check_output_path(path)
    if old is not None:
        clash = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
        if clash:
            raise ValueError(f"Cannot append to {str(path)!r}: settings differ (existing, requested): {clash}. "
                             "Use the dataset's settings or a new output path.")
    return old


def _collect_into(path: Path, old: dict | None, settings: dict, scenario: str, episodes: int, *, seed: int | None,
                  per_episode: int, duration: float | None, workers: int, progress: bool,
                  dagger: DaggerSettings | None) -> None:
    """Collect and write, episode by episode; the caller holds the dataset's :class:`DatasetLock`."""
    manifest = old or {
        "format_version": FORMAT_VERSION, **settings, "classes": list(CLASSES), "commands": list(COMMANDS),
        "episodes": 0, "frames": 0, "seeds": [], "episode_lengths": [], "episode_checksums": [], "capacity": 0,
    }
    start = seed if seed is not None else (max(manifest["seeds"]) + 1 if manifest["seeds"] else 0)
    seeds = [start + k for k in range(episodes)]
    repeated = sorted(set(seeds) & set(manifest["seeds"]))
    if repeated:
        raise ValueError(f"Seeds {repeated[:5]} are already in {str(path)!r}; pass another seed "
                         "(or none, to continue after the largest one).")
    need = manifest["frames"] + episodes * per_episode
    _check_free_space(path, settings, new_frames=need - manifest["frames"],
                      copied_frames=manifest["frames"] if manifest["capacity"] < need else 0)
    storage = _open_storage(path, max(manifest["capacity"], need), manifest["frames"])
    if manifest["frames"] and manifest["capacity"] < need:
        storage = _grow(path, storage, manifest["frames"], need)
    reserve_files(path / STORAGE)  # a dataset collected before reservation has sparse files
    manifest["capacity"] = max(manifest["capacity"], need)
    _write_manifest(path, manifest)  # a crash in the first episode leaves an empty dataset to append to
    kwargs = dict(image_size=tuple(settings["image_size"]), metres_per_pixel=settings["metres_per_pixel"],
                  frame_rate=settings["frame_rate"], duration=duration)
    jobs = [(scenario, s, kwargs, dagger) for s in seeds]
    bar = tqdm(total=episodes, desc=f"collect {scenario}", unit="episode", disable=not progress)
    pool = mp.get_context("fork").Pool(workers) if workers > 1 else None
    try:
        results = pool.imap(_collect_worker, jobs) if pool else map(_collect_worker, jobs)
        for s, stored in zip(seeds, results):
            for frames in stored:
                n, t = manifest["frames"], frames.shape[0]
                frames.set(keys.EPISODE, torch.full((t,), manifest["episodes"], dtype=torch.int64))
                storage.set(torch.arange(n, n + t), frames)
                manifest.update(episodes=manifest["episodes"] + 1, frames=n + t)
                manifest["episode_lengths"].append(t)
                manifest["episode_checksums"].append(episode_checksum(storage, n, t))
            storage.dumps(path / STORAGE)
            manifest["seeds"].append(s)
            _write_manifest(path, manifest)
            bar.update(1)
    finally:
        bar.close()
        if pool:
            pool.terminate()


def load_expert_data(path: str | os.PathLike, *, sampler=None) -> tuple[TensorDictReplayBuffer, dict]:
    """Reload a dataset: (``TensorDictReplayBuffer`` on its ``LazyMemmapStorage``, manifest dict)."""
    path = Path(path)
    manifest = read_manifest(path)
    frames = manifest["frames"]
    try:
        storage = _open_storage(path, manifest["capacity"], frames)
        last = storage.get(torch.tensor([frames - 1])) if frames else None
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - any failure here means missing or damaged files
        raise ValueError(f"The buffer at {str(path / STORAGE)!r} is missing or truncated ({err}); the manifest "
                         f"expects {frames} frames. Re-collect it, or delete the folder.") from err
    if last is not None and int(last.get(keys.EPISODE)) != manifest["episodes"] - 1:
        raise ValueError(f"The buffer at {str(path)!r} does not match its manifest (last frame's episode "
                         f"{int(last.get(keys.EPISODE))}, expected {manifest['episodes'] - 1}). Re-collect it.")
    _check_checksums(path, storage, manifest)
    buffer = TensorDictReplayBuffer(storage=storage, sampler=sampler) if sampler else TensorDictReplayBuffer(storage=storage)
    return buffer, manifest


__all__ = [
    "DatasetLock", "episode_checksum", "read_manifest", "collect_episode",
    "collect_expert_data", "collect_until", "load_expert_data",
]
