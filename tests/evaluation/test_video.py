"""Labelled GIFs: text lines, titled panels, the legend strip, exact palette colours, drive's video and its size."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from pfp_rl.config import PFPConfig
from pfp_rl.evaluation import drive as drive_module
from pfp_rl.evaluation import video
from pfp_rl.evaluation.drive import drive
from pfp_rl.evaluation.palette import INVALID_COLOUR, PALETTE
from pfp_rl.models import build_model

CFG = PFPConfig.preset("debug").replace(future={"action_conditioning": True})


def _frames(path: Path) -> list[np.ndarray]:
    """Every frame of a GIF as RGB [H, W, 3] uint8."""
    with Image.open(path) as gif:
        frames = []
        for i in range(gif.n_frames):
            gif.seek(i)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


def _has(image: np.ndarray, rgb) -> bool:
    return bool((image.reshape(-1, 3) == np.asarray(rgb, np.uint8)).all(1).any())


def test_a_text_line_shows_its_text():
    one, two = video.text_line("step 1/9", 80), video.text_line("step 2/9", 80)
    assert one.shape == (video.LINE_HEIGHT, 80, 3) and not np.array_equal(one, two)
    assert _has(one, video.TEXT) and not _has(video.text_line("", 80), video.TEXT)
    assert _has(video.text_line("COLLISION", 80, colour=video.ALERT), video.ALERT)


def test_titled_panels_in_rows_and_columns():
    panel = np.zeros((20, 30, 3), np.uint8)
    framed = video.column([video.text_line("caption", 90), video.row([video.titled(panel, "a"), panel])])
    assert framed.shape == (video.LINE_HEIGHT + 2 + video.LINE_HEIGHT + 20, 90, 3)
    assert video.upscale(panel, 3).shape == (60, 90, 3)
    assert video.panel_upscale(64) == 2 and video.panel_upscale(32) == 4


def test_the_legend_strip_shows_every_class_colour_and_wraps():
    wide, narrow = video.legend_strip(600, invalid=True), video.legend_strip(150, invalid=True)
    assert wide.shape[0] == video.LINE_HEIGHT and narrow.shape[0] > 2 * video.LINE_HEIGHT
    assert all(_has(wide, rgb) for rgb in [*PALETTE, INVALID_COLOUR])


def test_write_gif_keeps_the_label_colours_exact(tmp_path):
    rng = np.random.default_rng(0)
    labels = np.repeat(np.concatenate([PALETTE, INVALID_COLOUR[None], np.full((1, 3), 255, np.uint8)]), 8, 0)[None]
    frames = [np.concatenate([rng.integers(0, 256, (16, 64, 3), dtype=np.uint8), labels.repeat(4, 0)[:, :64]])
              for _ in range(3)]
    path = video.write_gif(tmp_path / "x.gif", frames, frame_ms=200, colours=24)
    decoded = _frames(path)
    assert len(decoded) == 3 and all(np.array_equal(d[16:], f[16:]) for d, f in zip(decoded, frames))
    with pytest.raises(ValueError, match="no frames"):
        video.write_gif(tmp_path / "empty.gif", [], frame_ms=200)
    with pytest.raises(ValueError, match="RGB uint8 frames"):
        video.write_gif(tmp_path / "wide.gif", [frames[0].astype(np.int64)], frame_ms=200)


def test_drive_video_frames_carry_titles_the_step_and_the_status(tmp_path, monkeypatch):
    recorded = []
    write = drive_module._write_video
    monkeypatch.setattr(drive_module, "_write_video", lambda path, frames, **kw: (recorded.append(frames),
                                                                                  write(path, frames, **kw)))
    drive("expert", model=build_model(CFG), scenario="highway", episodes=1, max_steps=3, video_dir=tmp_path)
    _, _, _, _, speeds, on_road, collided = recorded[0]  # pixels, odometry, commands, actions, ...
    frames = _frames(tmp_path / "expert_highway_ep0.gif")
    assert len(frames) == 3
    width, line = frames[0].shape[1], video.LINE_HEIGHT
    for s, frame in enumerate(frames):
        status = (f"step {s + 1}/3 · {s / 5:.1f} s · speed {speeds[s]:.1f} m/s · "
                  f"{'on road' if on_road[s] else 'OFF ROAD'} · {'COLLISION' if collided[s] else 'no collision'}")
        colour = video.TEXT if on_road[s] and not collided[s] else video.ALERT
        assert np.array_equal(frame[:line], video.text_line(status, width, colour=colour)), s
    assert not np.array_equal(frames[0][:line], frames[1][:line])
    panel = CFG.data.image_size[1] * video.panel_upscale(CFG.data.image_size[1])
    titles = ["ego view", "imagined +0.2 s", "imagined +0.4 s", "imagined +0.8 s"]  # 1, N_f / 2, N_f = 4 steps
    for j, title in enumerate(titles):
        x = j * (panel + 2)
        assert np.array_equal(frames[0][line + 2:2 * line + 2, x:x + panel], video.text_line(title, panel)), title
    assert all(_has(frames[0][-2 * line:], rgb) for rgb in PALETTE)  # the legend below


def test_drive_video_marks_a_collision_and_leaving_the_road(tmp_path):
    pixels = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    recording = (pixels, torch.zeros(3, 2), torch.zeros(3, dtype=torch.long), torch.zeros(3, 2), [5.0, 5.0, 4.0],
                 [True, False, True], [False, False, True])
    drive_module._write_video(tmp_path / "v.gif", recording, model=None, reward=None, frame_rate=5)
    status = [frame[:video.LINE_HEIGHT] for frame in _frames(tmp_path / "v.gif")]
    assert not _has(status[0], video.ALERT) and _has(status[1], video.ALERT) and _has(status[2], video.ALERT)


def test_drive_gif_stays_small(tmp_path):
    """The ego's noisy view dominated: 64 px views upscaled 4x in 256 colours took 29 KB a frame; now < 10 KB."""
    drive("expert", scenario="highway", episodes=1, max_steps=10, video_dir=tmp_path, image_size=(64, 64))
    path = tmp_path / "expert_highway_ep0.gif"
    assert len(_frames(path)) == 10
    assert path.stat().st_size < 10 * 10_000, path.stat().st_size
