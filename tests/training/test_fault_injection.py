"""Fault injection: ``collect`` and ``train`` killed at chosen and at random points, and a disk that fills up.

After every fault the dataset must load with each finished episode intact (its content checksum verified),
the next run must continue it to the same data as an uninterrupted run, and ``train --resume`` must end
with the same weights as a run that was never killed.
"""
from __future__ import annotations

import contextlib
import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

import pfp_rl.data.dataset as data
from pfp_rl.cli import main
from pfp_rl.config import PFPConfig
from pfp_rl.data.dataset import collect_expert_data, load_expert_data, read_manifest
from pfp_rl.data.synthetic import random_sampler
from pfp_rl.training.checkpoint import load_checkpoint, load_model
from pfp_rl.training.distributed import weights_digest
from pfp_rl.training.loop import train

REPO = Path(__file__).resolve().parents[2]
EPISODES = 3
SETTINGS = dict(image_size=(16, 16), duration=4, progress=False)

# Runs a collection in its own process; ``os._exit`` at the nth call of the patched writer is a kill -9 there:
# no exception, no finally, no flush.
COLLECT = textwrap.dedent(f"""
    import os, sys
    import pfp_rl.data.dataset as data
    out, point, nth = sys.argv[1], sys.argv[2], int(sys.argv[3])
    calls = [0]

    def dying(original):
        def wrapper(*args, **kwargs):
            calls[0] += 1
            if calls[0] == nth:
                if point == "set":  # half of the episode's rows reach the memmaps, then the process dies
                    storage, index, frames = args
                    original(storage, index[: len(index) // 2], frames[: len(index) // 2])
                os._exit(137)
            return original(*args, **kwargs)
        return wrapper

    if point == "set":
        data.ReservedMemmapStorage.set = dying(data.ReservedMemmapStorage.set)
    elif point == "dumps":
        data.ReservedMemmapStorage.dumps = dying(data.ReservedMemmapStorage.dumps)
    elif point == "manifest":  # the manifest's temporary file is written; the atomic rename never happens
        data.os.replace = dying(data.os.replace)
    print("started", flush=True)
    data.collect_expert_data(out, "intersection", {EPISODES}, image_size=(16, 16), duration=4, progress=False)
""")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The manifest of the same collection, never interrupted."""
    _, manifest = collect_expert_data(tmp_path_factory.mktemp("reference") / "ds", "intersection", EPISODES,
                                      **SETTINGS)
    return manifest


def _run_collect(out: Path, point: str, nth: int, *, kill_after: float | None = None) -> int:
    proc = subprocess.Popen([sys.executable, "-c", COLLECT, str(out), point, str(nth)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.stdout.readline().strip() == "started"
    if kill_after is not None:
        time.sleep(kill_after)
        proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=300)


def _check_survivor_and_continue(out: Path, reference: dict) -> None:
    """What a killed collection left loads with its finished episodes intact; the next run completes it."""
    finished = 0
    if (out / data.MANIFEST).exists():
        buffer, manifest = load_expert_data(out)  # verifies every finished episode's checksum
        finished = manifest["episodes"]
        assert manifest["episode_checksums"] == reference["episode_checksums"][:finished]
        assert len(buffer) == sum(reference["episode_lengths"][:finished])
    if (out / data.LOCK).exists():
        with pytest.raises(ValueError, match="stale writer lock .*`rm "):
            collect_expert_data(out, "intersection", EPISODES - finished, **SETTINGS)
        (out / data.LOCK).unlink()
    if finished < EPISODES:
        collect_expert_data(out, "intersection", EPISODES - finished, **SETTINGS)
    _, manifest = load_expert_data(out)
    for key in ("seeds", "episode_lengths", "episode_checksums"):
        assert manifest[key] == reference[key], key


@pytest.mark.slow
@pytest.mark.parametrize("point, nth", [
    ("set", 2),       # in the middle of writing episode 2's frames
    ("dumps", 2),     # episode 2's frames written, its storage metadata not
    ("manifest", 2),  # episode 1 stored, its manifest's atomic rename never happens
    ("manifest", 4),  # after the last episode's frames, before its manifest
])
def test_collect_killed_at_each_write_keeps_finished_episodes_and_continues(point, nth, reference, tmp_path):
    assert _run_collect(tmp_path / "ds", point, nth) == 137
    _check_survivor_and_continue(tmp_path / "ds", reference)


@pytest.mark.slow
def test_collect_killed_at_random_moments_keeps_finished_episodes_and_continues(reference, tmp_path):
    rng = random.Random(14)
    start = time.monotonic()
    collect_expert_data(tmp_path / "timing", "intersection", EPISODES, **SETTINGS)
    length = time.monotonic() - start
    for trial in range(3):
        _run_collect(tmp_path / f"ds{trial}", "none", 0, kill_after=rng.uniform(0, length))
        _check_survivor_and_continue(tmp_path / f"ds{trial}", reference)


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_disk_that_fills_during_collection_raises_and_keeps_finished_episodes(reference, tmp_path, monkeypatch):
    real, calls = data._write_manifest, []

    def fills_after_the_first_episode(path, manifest):
        calls.append(1)
        if len(calls) == 3:  # before the first episode, after it, then the disk is full
            _no_space()
        real(path, manifest)

    monkeypatch.setattr(data, "_write_manifest", fills_after_the_first_episode)
    with pytest.raises(OSError, match="No space left"):
        collect_expert_data(tmp_path / "ds", "intersection", EPISODES, **SETTINGS)
    monkeypatch.undo()
    assert read_manifest(tmp_path / "ds")["episodes"] == 1
    _check_survivor_and_continue(tmp_path / "ds", reference)


def test_a_full_disk_when_the_storage_is_reserved_exits_2_and_the_next_run_continues(reference, tmp_path,
                                                                                    monkeypatch, capsys):
    monkeypatch.setattr(os, "posix_fallocate", _no_space, raising=False)
    argv = ["collect", "--scenario", "intersection", "--episodes", str(EPISODES), "--resolution", "16",
            "--duration", "4", "--out", str(tmp_path / "ds")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "the disk is full" in err and "continues after them" in err and "Traceback" not in err
    monkeypatch.undo()
    _check_survivor_and_continue(tmp_path / "ds", reference)


def _mount_tmpfs(folder: Path, megabytes: int) -> bool:
    folder.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(folder)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_real_disk_filled_by_another_process_is_an_error_not_a_crash(tmp_path):
    # issue 14: the memmap's first write on a full disk killed the writer with SIGBUS (exit 139, no message)
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, 40):
        pytest.skip("needs root and a tmpfs mount to make a real small disk")
    try:
        script = textwrap.dedent(f"""
            import shutil
            import pfp_rl.data.dataset as data
            check = data._check_free_space
            def check_then_fill(path, settings, **kwargs):  # passes, then another process fills the disk
                check(path, settings, **kwargs)
                with open({str(disk / "filler")!r}, "wb") as f:
                    f.write(bytes(shutil.disk_usage(path).free - (1 << 20)))
            data._check_free_space = check_then_fill
            data.collect_expert_data({str(disk / "ds")!r}, "intersection", 3, image_size=(32, 32), progress=False)
        """)
        run = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                             env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
        assert run.returncode == 1, f"exit {run.returncode} (-7 or 139 is the SIGBUS crash)"
        assert "OSError: [Errno 28] No space left on device" in run.stderr
        assert read_manifest(disk / "ds")["episodes"] == 0  # an empty dataset the next run appends to
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


# Trains in its own process on synthetic batches, as tests/test_train.py does, and dies at the nth call of
# the patched point.
TRAIN = textwrap.dedent("""
    import os, sys
    import torch
    import pfp_rl.training.checkpoint as checkpoint
    import pfp_rl.training.loop as training
    from pfp_rl.config import PFPConfig
    from pfp_rl.data.synthetic import random_sampler
    out, point, nth = sys.argv[1], sys.argv[2], int(sys.argv[3])
    config = PFPConfig.preset("debug").replace(train=dict(steps=8, checkpoint_every=2, eval_every=100,
                                                          pretrain_steps=2))
    calls, draw = [0], random_sampler(config)

    def sample():  # called once for the evaluation batch, then once per pre-training and training step
        calls[0] += point == "step"
        if point == "step" and calls[0] == nth:
            os._exit(137)
        return draw()

    if point == "checkpoint":  # dies inside torch.save, with half a temporary file written (call 1: perception)
        save = torch.save
        def dying_save(obj, f, *args, **kwargs):
            calls[0] += 1
            if calls[0] == nth:
                f.write(b"half a checkpoint")
                os._exit(137)
            return save(obj, f, *args, **kwargs)
        checkpoint.torch.save = dying_save
    print("started", flush=True)
    training.train(config, sample=sample, out=out, progress=False, device="cpu", tensorboard=False)
""")


def _train_config() -> PFPConfig:
    return PFPConfig.preset("debug").replace(train=dict(steps=8, checkpoint_every=2, eval_every=100,
                                                        pretrain_steps=2))


@contextlib.contextmanager
def _one_thread():
    """One torch thread, as the killed subprocesses run (OMP_NUM_THREADS=1): float sums depend on the thread
    count, so weights are only bit-identical between runs with the same one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> str:
    """The weights digest of the same training run, never killed."""
    config = _train_config()
    with _one_thread():
        result = train(config, sample=random_sampler(config), out=tmp_path_factory.mktemp("full"), progress=False,
                       device="cpu", tensorboard=False)
    return weights_digest(load_model(result.checkpoint))


def _resume_and_digest(out: Path) -> str:
    config = _train_config()
    resume = (out / "checkpoints" / "latest.pt").exists()  # killed before the first checkpoint: start again
    with _one_thread():
        result = train(config, sample=random_sampler(config), out=out, progress=False, device="cpu", tensorboard=False,
                       resume=resume)
    return weights_digest(load_model(result.checkpoint))


@pytest.mark.slow
@pytest.mark.parametrize("point, nth", [
    ("step", 2),        # in the first pre-training step, before any checkpoint
    ("step", 7),        # in step 4, after the checkpoint at step 2
    ("checkpoint", 3),  # while the step-4 checkpoint replaces the step-2 one
])
def test_train_killed_at_each_point_resumes_to_the_same_weights(point, nth, uninterrupted, tmp_path):
    proc = subprocess.run([sys.executable, "-c", TRAIN, str(tmp_path / "run"), point, str(nth)], cwd=REPO,
                          capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert proc.returncode == 137, proc.stderr[-2000:]
    latest = tmp_path / "run" / "checkpoints" / "latest.pt"
    if nth > 2:  # the checkpoint left is whole and from step 2, never the half-written one
        assert load_checkpoint(latest)["step"] == 2
    assert _resume_and_digest(tmp_path / "run") == uninterrupted


@pytest.mark.slow
def test_train_killed_at_random_moments_resumes_to_the_same_weights(uninterrupted, tmp_path):
    rng = random.Random(14)
    for trial in range(2):
        out = tmp_path / f"run{trial}"
        proc = subprocess.Popen([sys.executable, "-c", TRAIN, str(out), "none", "0"], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert proc.stdout.readline().strip() == "started"
        time.sleep(rng.uniform(0.0, 3.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        assert _resume_and_digest(out) == uninterrupted
