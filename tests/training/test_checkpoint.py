"""Checkpoints: round trip, atomic writes, and clear errors for missing, truncated or foreign files."""
from __future__ import annotations

import os
import random
import re
import stat

import numpy as np
import pytest
import torch

from pfp_rl.checksum import tensors_checksum
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model
from pfp_rl.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_model,
    rng_state,
    save_checkpoint,
    set_rng_state,
)


@pytest.fixture
def debug_model():
    torch.manual_seed(0)
    return build_model("debug")


def test_round_trip_keeps_weights_optimizer_step_and_config(tmp_path, debug_model):
    optimizer = torch.optim.Adam(debug_model.parameters(), lr=1e-3)
    debug_model(random_batch(debug_model.config, 2))["prediction", "depth"].mean().backward()
    optimizer.step()
    path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model, optimizer=optimizer, step=7,
                           extra={"perception_frozen": False})
    payload = load_checkpoint(path)
    assert payload["step"] == 7
    assert PFPConfig.from_dict(payload["config"]) == debug_model.config
    assert payload["optimizer"]["state"]  # Adam moments were stored
    model = load_model(path)
    assert not model.training
    for (name, a), b in zip(debug_model.state_dict().items(), model.state_dict().values()):
        assert torch.equal(a, b), name


def test_load_model_gives_the_same_predictions(tmp_path, debug_model):
    debug_model.eval()
    save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    model = load_model(tmp_path / "ckpt.pt", device="cpu")
    batch = random_batch(debug_model.config, 2)
    batch["latent"] = torch.zeros(2, debug_model.config.distribution.latent_dim)
    a = debug_model(batch.clone())["prediction", "segmentation"]
    b = model(batch.clone())["prediction", "segmentation"]
    assert torch.equal(a, b)


def test_rng_state_round_trip():
    state = rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(5), random.random()
    set_rng_state(state)
    assert torch.equal(torch.rand(3), expected[0])
    assert np.array_equal(np.random.rand(3), expected[1])
    assert random.random() == expected[2]


def test_crash_mid_write_keeps_the_previous_checkpoint(tmp_path, debug_model, monkeypatch):
    path = save_checkpoint(tmp_path / "latest.pt", model=debug_model, step=1)

    def broken_save(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, model=debug_model, step=2)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["latest.pt"]  # no temporary file left behind


def test_truncated_checkpoint_is_a_clear_error(tmp_path, debug_model):
    path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_model(path)


def test_a_nan_weight_is_refused(tmp_path, debug_model):
    # issue 14: a NaN weight loaded silently and gave tables of dashes; --resume called it good
    path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    payload = torch.load(path, weights_only=True)
    name = next(k for k, v in payload["model"].items() if v.is_floating_point() and v.numel())
    payload["model"][name].view(-1)[0] = float("nan")
    payload.pop("checksum")  # a file without a checksum (written before checksums) is still checked for NaN
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"non-finite weights .*" + re.escape(name)):
        load_model(path)


def test_flipped_bytes_in_the_weights_are_caught_by_the_checksum(tmp_path, debug_model):
    # issue 14: of 20 random single-byte flips, 4 changed weights with no error
    path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    payload = torch.load(path, weights_only=True)
    name = next(k for k, v in payload["model"].items() if v.is_floating_point() and v.numel())
    payload["model"][name].view(-1)[0] += 1e-3  # finite, plausible, wrong
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="do not match the checksum"):
        load_checkpoint(path)
    rng = random.Random(0)
    original = save_checkpoint(tmp_path / "good.pt", model=debug_model).read_bytes()
    caught = 0
    for _ in range(20):
        data = bytearray(original)
        data[rng.randrange(len(data))] ^= 0xFF
        (tmp_path / "flip.pt").write_bytes(bytes(data))
        try:
            model = load_model(tmp_path / "flip.pt")
        except CheckpointError:
            caught += 1
            continue
        assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), debug_model.state_dict().values()))
    assert caught >= 1


def test_shipped_checkpoints_carry_a_checksum():
    from pfp_rl.study.run import DEFAULT_CHECKPOINTS, default_checkpoint

    for role in DEFAULT_CHECKPOINTS:
        payload = load_checkpoint(default_checkpoint(role))
        assert payload["checksum"] == tensors_checksum(payload["model"])


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="No checkpoint at"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a pfp_rl checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_checkpoint_from_another_config(tmp_path, debug_model):
    path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    other = debug_model.config.replace(dynamics={"model": "convgru"})
    with pytest.raises(CheckpointError, match="dynamics.model: checkpoint 'temporal_block' vs requested 'convgru'"):
        load_model(path, config=other)
    # Only the training settings differ: fine.
    load_model(path, config=debug_model.config.replace(train={"lr": 1.0}))


def test_weights_that_do_not_fit(tmp_path, debug_model):
    payload_path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    payload = torch.load(payload_path, weights_only=True)
    payload["model"].pop(next(iter(payload["model"])))
    payload["checksum"] = tensors_checksum(payload["model"])  # a sound checkpoint of another architecture
    torch.save(payload, payload_path)
    with pytest.raises(CheckpointError, match="do not fit this model"):
        load_model(payload_path)


def test_checkpoint_is_readable_like_any_file_it_replaces(tmp_path, debug_model):
    # Regression: mkstemp made every checkpoint private (0600), so shipped assets were unreadable.
    mask = os.umask(0o022)
    try:
        path = save_checkpoint(tmp_path / "ckpt.pt", model=debug_model)
    finally:
        os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_exported_weights_load_like_the_checkpoint_without_optimiser(tmp_path):
    from pfp_rl.training.checkpoint import export_weights
    from pfp_rl.training.distributed import weights_digest

    model = build_model("debug")
    model.freeze_perception()
    source = save_checkpoint(tmp_path / "run.pt", model=model, optimizer=torch.optim.Adam(model.parameters()), step=7,
                             extra={"perception_frozen": True})
    target = export_weights(source, tmp_path / "shipped.pt")
    payload = load_checkpoint(target)
    assert payload["optimizer"] is None and payload["rng"] is None and payload["step"] == 7
    assert payload["extra"]["perception_frozen"] and target.stat().st_size < source.stat().st_size
    assert weights_digest(load_model(target)) == weights_digest(load_model(source))


def test_export_records_the_camera_scale_of_a_run_from_before_training_recorded_it(tmp_path):
    from pfp_rl.training.checkpoint import export_weights
    from pfp_rl.training.distributed import weights_digest

    source = save_checkpoint(tmp_path / "run.pt", model=build_model("debug"), step=1)
    target = export_weights(source, tmp_path / "shipped.pt", metres_per_pixel=0.75)
    assert load_model(target).config.data.metres_per_pixel == 0.75
    assert weights_digest(load_model(target)) == weights_digest(load_model(source))
    with pytest.raises(CheckpointError, match=r"recorded a camera of 0.75 m/px; it cannot be exported as 1.0 m/px"):
        export_weights(target, tmp_path / "other.pt", metres_per_pixel=1.0)


def test_a_model_trained_on_the_next_controls_is_exported_to_read_the_last_ones(tmp_path):
    from pfp_rl.training.checkpoint import export_weights
    from pfp_rl.training.distributed import weights_digest

    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4, "odometry": True})
    source = save_checkpoint(tmp_path / "run.pt", model=build_model(cfg), step=1)
    target = load_model(export_weights(source, tmp_path / "shipped.pt", odometry_controls="last"))
    assert target.config.decoder.odometry_controls == "last"
    assert target.present_path.odometry_frame == cfg.data.present_index - 1
    assert weights_digest(target) == weights_digest(load_model(source))
    with pytest.raises(ValueError, match="Unknown decoder.odometry_controls 'now'"):
        export_weights(source, tmp_path / "bad.pt", odometry_controls="now")
    with pytest.raises(ValueError, match="cannot switch decoder.odometry_controls from 'next' to 'predicted'"):
        export_weights(source, tmp_path / "bad.pt", odometry_controls="predicted")
    forecast = save_checkpoint(tmp_path / "forecast.pt", step=1, model=build_model(
        cfg.replace(decoder={"odometry_controls": "predicted"})))
    with pytest.raises(ValueError, match="from 'predicted' to 'last'.*weights of its own"):
        export_weights(forecast, tmp_path / "bad.pt", odometry_controls="last")
    assert load_model(export_weights(forecast, tmp_path / "same.pt")).io.ego_forecast


def test_weight_free_decoder_options_are_set_on_the_exported_copy_and_no_others(tmp_path):
    from pfp_rl.training.checkpoint import export_weights
    from pfp_rl.training.distributed import weights_digest

    cfg = PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "pinned_class": 4})
    source = save_checkpoint(tmp_path / "run.pt", model=build_model(cfg), step=1)
    target = load_model(export_weights(source, tmp_path / "shipped.pt",
                                       decoder={"pin_footprint": True, "warp_depth": False}))
    assert target.config.decoder.pin_footprint and not target.config.decoder.warp_depth
    assert target.present_path.pin_footprint and not target.present_path.warp_depth
    assert weights_digest(target) == weights_digest(load_model(source))
    with pytest.raises(ValueError, match=r"change no weight.*got \['rigid_flow'\]"):
        export_weights(source, tmp_path / "bad.pt", decoder={"rigid_flow": True})
