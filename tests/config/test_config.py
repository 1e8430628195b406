"""Config presets, validation messages and round trips."""
from __future__ import annotations

import json

import pytest

from pfp_rl.config import PRESETS, PFPConfig


@pytest.mark.parametrize("name", PRESETS)
def test_presets_build_and_round_trip(name):
    cfg = PFPConfig.preset(name)
    assert cfg.name == name
    assert PFPConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_paper_preset_has_the_papers_sizes():
    cfg = PFPConfig.preset("paper")
    assert cfg.data.image_size == (224, 480)
    assert (cfg.data.past_frames, cfg.data.future_frames) == (5, 10)
    assert cfg.dynamics.channels == (80, 88, 96, 104) and cfg.dynamics.kernel == (2, 3, 3)
    assert cfg.dynamics.residual_convs == 4 and cfg.dynamics.receptive_field == 5
    assert cfg.distribution.latent_dim == 16 and cfg.distribution.channels == (52, 52)
    assert (cfg.future.layers, cfg.future.residual_convs) == (5, 3)
    loss = cfg.loss
    assert (loss.gamma_future, loss.lambda_segmentation, loss.lambda_depth, loss.lambda_flow) == (0.6, 1.0, 1.0, 0.5)
    assert (loss.lambda_probabilistic, loss.gamma_control, loss.lambda_control) == (0.005, 0.7, 1.0)
    assert cfg.train.lr == 3e-4


def test_future_offsets_follow_the_paper():
    # J = {nT | 0 <= n <= floor(N_f / T)} U {N_f}
    cfg = PFPConfig.preset("paper")
    assert cfg.data.future_offsets == (0, 5, 10)
    cfg = PFPConfig.preset("debug")
    assert cfg.data.future_offsets == (0, 3, 4)
    assert cfg.data.sequence_length == 7 and cfg.data.present_index == 2


def test_unknown_preset_lists_choices():
    with pytest.raises(ValueError, match=r"Unknown preset 'tiny'; expected one of \('debug', 'cpu', 'paper'\)"):
        PFPConfig.preset("tiny")


def test_unknown_temporal_model_lists_choices():
    with pytest.raises(ValueError, match=r"Unknown temporal model 'lstm'; expected one of \('temporal_block'"):
        PFPConfig.preset("debug").replace(dynamics={"model": "lstm"})


def test_unknown_ablation_lists_choices():
    with pytest.raises(ValueError, match=r"Unknown Temporal Block ablation 'vi'"):
        PFPConfig.preset("debug").replace(dynamics={"ablation": "vi"})


def test_image_size_must_fit_the_encoder():
    with pytest.raises(ValueError, match=r"data.image_size \(30, 32\) must be divisible by the perception downsampling 4"):
        PFPConfig.preset("debug").replace(data={"image_size": (30, 32)})


def test_control_horizon_bounds():
    with pytest.raises(ValueError, match=r"control_horizon must be in \[1, future_frames \+ 1 = 5\], got 9"):
        PFPConfig.preset("debug").replace(data={"control_horizon": 9})


def test_camera_scale_is_none_or_a_plausible_number():
    assert PFPConfig.preset("cpu").data.metres_per_pixel is None  # training records it from its data
    with pytest.raises(ValueError, match=r"data.metres_per_pixel must be None or a number in \[0.05, 10\], got 0"):
        PFPConfig.preset("debug").replace(data={"metres_per_pixel": 0})


def test_from_dict_rejects_unknown_fields():
    d = PFPConfig.preset("debug").to_dict()
    d["loss"]["lambda_gan"] = 1.0
    with pytest.raises(ValueError, match=r"Unknown fields \['lambda_gan'\] in config part 'loss'"):
        PFPConfig.from_dict(d)


def test_ablations_only_apply_to_the_temporal_block():
    with pytest.raises(ValueError, match=r"ablation='i' applies to the Temporal Block only, got model='res3d'"):
        PFPConfig.preset("debug").replace(dynamics={"model": "res3d", "ablation": "i"})


@pytest.mark.parametrize("model,expected", [("temporal_block", 3), ("res3d", 5), ("s3d", 3), ("static", 1), ("convgru", None)])
def test_receptive_field_per_temporal_model(model, expected):
    # debug: 2 layers with k_t = 2
    assert PFPConfig.preset("debug").replace(dynamics={"model": model}).dynamics.receptive_field == expected


def test_cpu_preset_is_the_learning_recipe_and_paper_stays_faithful():
    from pfp_rl.config.presets import EGO_CLASS
    from pfp_rl.envs.bev import EGO

    assert EGO_CLASS == EGO
    cpu, paper = PFPConfig.preset("cpu"), PFPConfig.preset("paper")
    assert (cpu.decoder.present_path, cpu.decoder.pinned_class, cpu.decoder.present_stage) == ("warp", EGO, 1)
    assert cpu.control.detach_dynamics and cpu.control.speed_scale != 1.0 and cpu.train.pretrain_steps >= 1500
    assert paper.decoder.present_path == "none" and not paper.control.detach_dynamics
    assert cpu.decoder.odometry and not paper.decoder.odometry  # the paper's model sees only images
    assert cpu.decoder.pin_segmentation and cpu.decoder.freeze_odometry  # docs/LEARNING.md, the ego's trail
    assert not cpu.decoder.warp_depth and paper.decoder.warp_depth  # docs/LEARNING.md, depth in place
    assert cpu.decoder.pin_footprint and not paper.decoder.pin_footprint
    assert cpu.decoder.pin_argmax and not paper.decoder.pin_argmax
    assert cpu.decoder.depth_cast_weight == 0.5 and paper.decoder.depth_cast_weight == 0.0  # the cast of the scene
    assert not cpu.decoder.learned_flow and paper.decoder.learned_flow  # docs/LEARNING.md, unseen scenes
    assert (paper.control.speed_offset, paper.control.speed_scale, paper.control.steering_scale) == (0.0, 1.0, 1.0)
    assert paper.loss.gamma_future == 0.6
