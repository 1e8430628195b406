"""Pictures of sampled futures: fixed palette, colour wheel, and the PNG / GIF files."""
from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import torch

from pfp_rl.config import PFPConfig
from pfp_rl.model import build_model
from pfp_rl.synthetic import random_batch
from pfp_rl.baselines import constant_motion
from pfp_rl.visualize import PALETTE, colour_depth, colour_flow, colour_segmentation, sequence_panels, visualize


def test_segmentation_uses_the_fixed_palette():
    labels = torch.arange(6).reshape(2, 3)
    rgb = colour_segmentation(labels, 6)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb.reshape(6, 3), PALETTE)
    assert colour_segmentation(labels, 8).shape == (2, 3, 3)  # more classes than the palette


def test_flow_colour_wheel_and_depth():
    flow = torch.zeros(2, 4, 4)
    flow[0, :, 2:] = 3.0
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    valid[0, 0, 0] = False
    rgb = colour_flow(flow, valid, max_flow=3.0)
    assert (rgb[1, 0] == 255).all()  # no motion: white
    assert not (rgb[1, 3] == 255).all()  # full motion: saturated
    assert (rgb[0, 0] == 0).all()  # invalid: black
    near, far = colour_depth(torch.tensor([[[1.0, 40.0]]]))[0]
    assert near.sum() > far.sum()  # near is bright


def test_visualize_writes_png_and_gif(tmp_path):
    cfg = PFPConfig.preset("debug")
    batch = random_batch(cfg, 2)
    paths = visualize(build_model(cfg), [batch], tmp_path, sequences=2, num_samples=2)
    assert [p.name for p in paths] == ["sequence_0.png", "sequence_1.png"]
    image = imageio.imread(paths[0])
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300
    gif = imageio.mimread(tmp_path / "sequence_0.gif")
    assert len(gif) == cfg.data.sequence_length


def test_the_constant_motion_baseline_is_one_more_row():
    cfg = PFPConfig.preset("debug")
    sequence = random_batch(cfg, 1)[0]
    model = build_model(cfg)
    with_row = sequence_panels(model, sequence, num_samples=2)
    without = sequence_panels(model, sequence, num_samples=2, baseline=False)
    assert len(with_row["rows"]) == len(without["rows"]) + 1 and with_row["header_rows"] == 5
    name, panels = with_row["rows"][4]
    assert name.startswith("constant motion (baseline")
    t, n_f = cfg.data.present_index, cfg.data.future_frames
    warped = constant_motion(sequence.unsqueeze(0), present_index=t, future_frames=n_f)["segmentation"][0]
    assert panels[: t + 1] == [None] * (t + 1)
    assert np.array_equal(panels[-1], colour_segmentation(warped[-1], cfg.data.num_classes))
