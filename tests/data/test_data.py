"""Expert data on disk: collection, reload, appending, interruption, sequence sampling, balancing."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import pfp_rl.data.dataset as data
from pfp_rl import keys
from pfp_rl.data.dataset import MANIFEST, collect_episode, collect_expert_data, load_expert_data
from pfp_rl.data.sampling import SequenceSampler, balancing_weights

SMALL = dict(image_size=(16, 16), duration=8, progress=False)


@pytest.fixture(scope="module")
def highway_dataset(tmp_path_factory):
    """Four 8 s intersection episodes at 16x16 (routes left / straight / right by seed)."""
    path = tmp_path_factory.mktemp("data") / "intersection"
    collect_expert_data(path, "intersection", 4, seed=0, **SMALL)
    return path


def test_manifest_and_layout(highway_dataset):
    buffer, manifest = load_expert_data(highway_dataset)
    assert manifest["scenario"] == "intersection" and manifest["frame_rate"] == 5
    assert manifest["image_size"] == [16, 16] and manifest["classes"][4] == "ego"
    assert manifest["seeds"] == [0, 1, 2, 3] and manifest["frames"] == len(buffer) == sum(manifest["episode_lengths"])
    row = buffer.storage.get(torch.tensor([0]))
    assert row[keys.PIXELS].shape == (1, 3, 16, 16) and row[keys.PIXELS].dtype == torch.uint8
    assert row[keys.FLOW].shape == (1, 2, 16, 16) and row[keys.DEPTH_VALID].dtype == torch.bool
    assert row[keys.ACTION].shape == (1, 2) and row[keys.COMMAND].shape == (1,)
    done = buffer.storage.get(slice(0, len(buffer)))[keys.NEXT, keys.DONE].reshape(-1)
    ends = np.cumsum(manifest["episode_lengths"]) - 1
    assert torch.equal(torch.nonzero(done).reshape(-1), torch.as_tensor(ends))


def test_same_seed_same_episode():
    a = collect_episode("roundabout", 3, image_size=(16, 16), duration=2)
    b = collect_episode("roundabout", 3, image_size=(16, 16), duration=2)
    assert (a == b).all()


def test_two_workers_give_the_same_data_as_one(tmp_path):
    one, _ = collect_expert_data(tmp_path / "one", "roundabout", 2, seed=5, image_size=(16, 16), duration=2, progress=False)
    two, _ = collect_expert_data(tmp_path / "two", "roundabout", 2, seed=5, image_size=(16, 16), duration=2,
                                 progress=False, workers=2)
    n = len(one)
    assert n == len(two) and (one.storage.get(slice(0, n)) == two.storage.get(slice(0, n))).all()


def test_sequences_never_span_episodes(highway_dataset):
    buffer, _ = load_expert_data(highway_dataset)
    batch = SequenceSampler(buffer, sequence_length=6, batch_size=64, balanced=False, seed=0).sample()
    assert batch.batch_size == (64,) and batch[keys.PIXELS].shape == (64, 6, 3, 16, 16)
    episode = batch[keys.EPISODE]
    assert (episode == episode[:, :1]).all()
    assert (batch["index"].diff(dim=1) == 1).all(), "consecutive frames"
    done = batch[keys.NEXT, keys.DONE][..., 0]
    assert not done[:, :-1].any(), "no episode end inside a window"
    stored = buffer.storage.get(batch["index"][:, -1])[keys.NEXT, keys.DONE][:, 0]
    assert torch.equal(done[:, -1], stored), "done flags are the stored ones, never rewritten"


def test_each_sampled_frame_gets_the_flow_that_leads_to_it(highway_dataset):
    # stored row s holds the step s -> s+1; the sampled frame s holds the step s-1 -> s (the stored row before),
    # invalid where row s starts its episode, and the storage on disk is left as it was
    buffer, _ = load_expert_data(highway_dataset)
    n = len(buffer)
    stored = buffer.storage.get(torch.arange(n))
    flow, valid, episode = stored[keys.FLOW].clone(), stored[keys.FLOW_VALID].clone(), stored[keys.EPISODE].reshape(-1)
    batch = SequenceSampler(buffer, sequence_length=5, batch_size=200, balanced=False, seed=0).sample()
    firsts = 0
    for row, f, v in zip(batch["index"].reshape(-1), batch[keys.FLOW].flatten(0, 1), batch[keys.FLOW_VALID].flatten(0, 1)):
        if row > 0 and episode[row - 1] == episode[row]:
            assert torch.equal(f, flow[row - 1]) and torch.equal(v, valid[row - 1])
        else:
            firsts += 1
            assert not v.any() and not f.any()
    assert firsts > 0, "some window starts its episode"
    assert valid.any() and torch.equal(buffer.storage.get(torch.arange(n))[keys.FLOW], flow)


def test_sampling_is_seeded(highway_dataset):
    a = SequenceSampler(highway_dataset, sequence_length=5, batch_size=8, seed=1).sample()["index"]
    b = SequenceSampler(highway_dataset, sequence_length=5, batch_size=8, seed=1).sample()["index"]
    assert torch.equal(a, b)


def test_balanced_sampling_flattens_the_steering_histogram(highway_dataset):
    buffer, _ = load_expert_data(highway_dataset)
    edges = None
    spreads = {}
    for balanced in (False, True):
        batch = SequenceSampler(buffer, sequence_length=5, batch_size=2000, balanced=balanced,
                                present_index=2, seed=0).sample()
        steer = batch[keys.STEERING][:, 2, 0].numpy()
        if edges is None:
            edges = np.linspace(steer.min(), steer.max() + 1e-6, 9)
        hist = np.histogram(np.clip(steer, edges[0], edges[-1]), edges)[0] / len(steer)
        spreads[balanced] = hist.max()  # a flat histogram has no dominant bin
    assert spreads[True] < spreads[False] - 0.1, spreads


def test_balancing_weights_favour_rare_steering():
    steering = torch.cat([torch.zeros(90) + torch.linspace(-0.01, 0.01, 90), torch.linspace(0.3, 0.6, 10)])
    speed = torch.linspace(5, 10, 100)
    w = balancing_weights(steering, speed, steering_bins=10, speed_bins=2)
    assert w.sum().item() == pytest.approx(1.0)
    assert w[90:].sum() > 0.4, "10% of frames turning must get a large share"
    # A point mass (steering exactly 0) keeps a share instead of vanishing.
    w0 = balancing_weights(torch.cat([torch.zeros(50), torch.linspace(0.1, 1, 50)]), torch.ones(100))
    assert 0.02 < w0[:50].sum() < 0.5


def test_appending_keeps_the_old_episodes(highway_dataset, tmp_path):
    path = tmp_path / "copy"
    shutil.copytree(highway_dataset, path)
    before, m0 = load_expert_data(path)
    old = before.storage.get(slice(0, len(before))).clone()
    after, m1 = collect_expert_data(path, "intersection", 1, **SMALL)
    assert m1["episodes"] == 5 and m1["seeds"][-1] == 4 and len(after) == m0["frames"] + m1["episode_lengths"][-1]
    assert (after.storage.get(slice(0, len(old))) == old).all()
    with pytest.raises(ValueError, match=r"Seeds \[0\] are already in"):
        collect_expert_data(path, "intersection", 1, seed=0, **SMALL)
    with pytest.raises(ValueError, match=r"settings differ .*image_size"):
        collect_expert_data(path, "intersection", 1, image_size=(32, 32), duration=1, progress=False)


def test_interrupted_collection_keeps_completed_episodes(tmp_path, monkeypatch):
    real = data._collect_worker
    calls = []

    def flaky(job):
        calls.append(job)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(data, "_collect_worker", flaky)
    with pytest.raises(KeyboardInterrupt):
        collect_expert_data(tmp_path / "cut", "roundabout", 3, image_size=(16, 16), duration=1, progress=False)
    buffer, manifest = load_expert_data(tmp_path / "cut")
    assert manifest["episodes"] == 1 and len(buffer) == manifest["episode_lengths"][0] > 0


def test_output_path_holding_something_else(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"exists and holds something else \(no manifest.json\)"):
        collect_expert_data(tmp_path, "intersection", 1, **SMALL)


def test_missing_and_truncated_buffers(highway_dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"No expert dataset at .*manifest.json is missing"):
        load_expert_data(tmp_path / "nothing")
    path = tmp_path / "broken"
    shutil.copytree(highway_dataset, path)
    pixels = next((path / data.STORAGE).rglob("pixels.memmap"))
    with open(pixels, "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match=r"missing or truncated .*Re-collect"):
        load_expert_data(path)
    # issue 14: the check used to extend the file with zeros, so the second load trained on black frames
    assert pixels.stat().st_size == 100
    with pytest.raises(ValueError, match=r"missing or truncated .*pixels"):
        load_expert_data(path)
    with pytest.raises(ValueError, match=r"missing or truncated"):  # appending to it is refused alike
        collect_expert_data(path, "intersection", 1, **SMALL)
    assert pixels.stat().st_size == 100
    shutil.rmtree(path / data.STORAGE)
    with pytest.raises(ValueError, match=r"missing or truncated"):
        load_expert_data(path)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(scenario="parking"), r"Unknown scenario 'parking'; expected one of"),
        (dict(episodes=0), r"episodes must be a positive int, got 0"),
        (dict(frame_rate=7), r"frame_rate=7 does not divide"),
    ],
)
def test_bad_collection_arguments(tmp_path, kwargs, match):
    args = dict(scenario="intersection", episodes=1) | kwargs
    with pytest.raises(ValueError, match=match):
        collect_expert_data(tmp_path / "x", args.pop("scenario"), args.pop("episodes"), **args, progress=False)


@pytest.mark.slow
def test_cli_collect(tmp_path, run_cli):
    out = tmp_path / "cli"
    done = run_cli("collect", "--scenario", "roundabout", "--episodes", "1", "--duration", "1", "--resolution", "16",
                   "--out", out, "--no-progress", timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads((out / MANIFEST).read_text())["episodes"] == 1
    from pfp_rl.cli import main

    assert main(["collect", "--scenario", "moon", "--episodes", "1", "--out", str(tmp_path / "y")]) == 2


def test_a_second_writer_is_refused_with_the_first_ones_pid(highway_dataset):
    # issue 14: two `collect` runs into one --out used to mix their episodes silently
    before = load_expert_data(highway_dataset)[1]
    with data.DatasetLock(highway_dataset):
        with pytest.raises(ValueError, match=rf"being written by another `pfp-rl collect` \(pid {os.getpid()}\)"):
            collect_expert_data(highway_dataset, "intersection", 1, **SMALL)
    assert load_expert_data(highway_dataset)[1] == before
    assert not (highway_dataset / data.LOCK).exists()


def test_a_stale_lock_says_how_to_clear_it(highway_dataset):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (highway_dataset / data.LOCK).write_text(str(dead.pid))
    try:
        with pytest.raises(ValueError, match=rf"stale writer lock \(pid {dead.pid} is not running.*rm "):
            collect_expert_data(highway_dataset, "intersection", 1, **SMALL)
    finally:
        (highway_dataset / data.LOCK).unlink()


@pytest.mark.slow
def test_two_concurrent_collects_into_one_folder(tmp_path):
    out = tmp_path / "cc"
    cli = [sys.executable, "-c", "import sys; from pfp_rl.cli import main; sys.exit(main())", "collect",
           "--scenario", "intersection", "--resolution", "16", "--duration", "4", "--out", str(out), "--no-progress"]
    first = subprocess.Popen([*cli, "--episodes", "40"], stderr=subprocess.PIPE, text=True)  # outlasts the second's start
    while not (out / data.LOCK).exists() and first.poll() is None:
        time.sleep(0.05)
    second = subprocess.run([*cli, "--episodes", "2", "--seed", "100"], capture_output=True, text=True, timeout=120)
    assert first.wait(timeout=300) == 0
    assert second.returncode == 2 and "being written by another" in second.stderr and "Traceback" not in second.stderr
    buffer, manifest = load_expert_data(out)
    assert manifest["seeds"] == list(range(40))
    episode = buffer.storage.get(slice(0, manifest["frames"]))[keys.EPISODE]
    assert torch.equal(episode, torch.repeat_interleave(torch.arange(40), torch.tensor(manifest["episode_lengths"])))


@pytest.mark.parametrize("text, match", [
    ("{not json", r"manifest.json is not valid JSON"),
    ("[1, 2]", r"manifest.json holds a JSON list"),
    ('{"scenario": "intersection"}', r"manifest.json lacks \['frame_rate'"),
])
def test_a_damaged_manifest_names_the_file_and_what_is_wrong(highway_dataset, tmp_path, text, match):
    # issue 14: a manifest without frames or one that is a JSON list gave tracebacks
    path = tmp_path / "damaged"
    shutil.copytree(highway_dataset, path)
    (path / data.MANIFEST).write_text(text)
    with pytest.raises(ValueError, match=match):
        load_expert_data(path)
    with pytest.raises(ValueError, match=match):
        collect_expert_data(path, "intersection", 1, **SMALL)


def test_a_manifest_whose_counts_disagree_is_refused(highway_dataset, tmp_path):
    path = tmp_path / "counts"
    shutil.copytree(highway_dataset, path)
    manifest = json.loads((path / data.MANIFEST).read_text())
    manifest["frames"] += 7
    (path / data.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="inconsistent"):
        load_expert_data(path)


def test_a_disk_too_small_is_refused_before_collecting(tmp_path, monkeypatch):
    # issue 14: a full disk during collect segfaulted (a memmap write raises SIGBUS, not an error)
    free = shutil.disk_usage(tmp_path)._replace(free=10_000)
    monkeypatch.setattr(data.shutil, "disk_usage", lambda path: free)
    with pytest.raises(ValueError, match=r"needs about \d+ MB and its disk has 0 MB free"):
        collect_expert_data(tmp_path / "small", "intersection", 2, **SMALL)
    assert not (tmp_path / "small" / data.LOCK).exists()


def test_a_crash_in_the_first_episode_leaves_a_dataset_to_append_to(tmp_path, monkeypatch):
    # issue 14: it left a folder without a manifest, which could not be appended to
    def crash(self, *args, **kwargs):  # the first episode's frames are in the memmaps, then the process dies
        raise RuntimeError("killed")

    monkeypatch.setattr(data.ReservedMemmapStorage, "dumps", crash)
    with pytest.raises(RuntimeError, match="killed"):
        collect_expert_data(tmp_path / "first", "intersection", 1, **SMALL)
    assert any((tmp_path / "first" / data.STORAGE).rglob("*.memmap"))
    monkeypatch.undo()
    _, manifest = collect_expert_data(tmp_path / "first", "intersection", 1, **SMALL)
    assert manifest["episodes"] == 1 and manifest["seeds"] == [0]


def test_a_flipped_byte_in_an_episode_is_caught_by_its_checksum(highway_dataset, tmp_path):
    # issue 14: a damaged copy of the frames loaded silently
    path = tmp_path / "flipped"
    shutil.copytree(highway_dataset, path)
    _, manifest = load_expert_data(path)
    assert len(manifest["episode_checksums"]) == 4 and all(len(c) == 64 for c in manifest["episode_checksums"])
    pixels = next((path / data.STORAGE).rglob("pixels.memmap"))
    row = pixels.stat().st_size // manifest["capacity"]
    offset = (manifest["episode_lengths"][0] + 3) * row  # a frame of episode 1
    with open(pixels, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ValueError, match=r"damaged: the content of episode\(s\) \[1\] differs from the checksum"):
        load_expert_data(path)


def test_a_dataset_collected_before_checksums_loads_and_appending_adds_them(highway_dataset, tmp_path):
    path = tmp_path / "legacy"
    shutil.copytree(highway_dataset, path)
    manifest = json.loads((path / MANIFEST).read_text())
    del manifest["episode_checksums"]
    (path / MANIFEST).write_text(json.dumps(manifest))
    _, loaded = load_expert_data(path)
    assert loaded["episode_checksums"] == [None] * 4  # not verifiable, and said so
    _, appended = collect_expert_data(path, "intersection", 1, **SMALL)
    assert appended["episode_checksums"][:4] == [None] * 4 and len(appended["episode_checksums"][4]) == 64


def test_a_manifest_with_a_checksum_list_of_the_wrong_length_is_refused(highway_dataset, tmp_path):
    path = tmp_path / "short"
    shutil.copytree(highway_dataset, path)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["episode_checksums"] = manifest["episode_checksums"][:2]
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="4 episodes but 2 episode checksums"):
        load_expert_data(path)


def test_a_reader_never_modifies_the_dataset(highway_dataset, tmp_path):
    path = tmp_path / "read"
    shutil.copytree(highway_dataset, path)

    def snapshot():
        return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(path.rglob("*")) if p.is_file()}

    before = snapshot()
    buffer, _ = load_expert_data(path)
    SequenceSampler(buffer, sequence_length=5, batch_size=8, seed=0).sample()
    del buffer
    assert snapshot() == before
    if os.geteuid() != 0:  # root may write anyway; elsewhere a read-only copy must load
        for p in path.rglob("*"):
            p.chmod(p.stat().st_mode & ~0o222)
        load_expert_data(path)[0].sample(4)


def test_the_storage_forgets_rows_written_after_the_last_manifest_only(tmp_path):
    storage = data.ReservedMemmapStorage(8, scratch_dir=tmp_path / "s")
    storage.set(torch.arange(5), TensorDict({"x": torch.arange(5)}, [5]))
    storage.forget_after(3)
    assert len(storage) == 3
    with pytest.raises(ValueError, match="holds 3 rows, not the 4 expected"):
        storage.forget_after(4)


def test_streamed_fixed_batches_are_the_listed_ones_and_leave_the_callers_rng_alone(tiny_intersection):
    from pfp_rl.config.pfp_config import PFPConfig
    from pfp_rl.data.sources import fixed_batches, iter_fixed_batches

    config = PFPConfig.preset("debug")
    listed = fixed_batches([tiny_intersection], config, sequences=7, batch_size=3, seed=5)
    torch.manual_seed(0)
    alone = torch.rand(3)
    torch.manual_seed(0)
    streamed, interleaved = [], []
    for batch in iter_fixed_batches([tiny_intersection], config, sequences=7, batch_size=3, seed=5):
        streamed.append(batch)
        interleaved.append(torch.rand(1))  # the caller draws between batches
    assert torch.equal(torch.cat(interleaved), alone)  # its draws are those it makes alone
    assert [b.batch_size[0] for b in streamed] == [3, 3, 1]
    for a, b in zip(listed, streamed, strict=True):
        assert torch.equal(a.get("index"), b.get("index")) and torch.equal(a.get(keys.PIXELS), b.get(keys.PIXELS))
