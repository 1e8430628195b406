"""Pictures of sampled futures: one palette and legend, one depth scale, invalid pixels, scores, the files."""
from __future__ import annotations

import imageio.v2 as imageio
import matplotlib
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pfp_rl import keys
from pfp_rl.config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.envs.bev import CLASSES
from pfp_rl.evaluation import pictures as visualize_module
from pfp_rl.evaluation.baselines import constant_motion, repeat_frame
from pfp_rl.evaluation.metrics import epe_per_image, iou, silog_per_image
from pfp_rl.evaluation.palette import (
    CLASS_COLOURS,
    INVALID_COLOUR,
    INVALID_LABEL,
    PALETTE,
    class_palette,
    colour_classes,
    legend_entries,
    legend_handles,
)
from pfp_rl.evaluation.pictures import (
    colour_depth,
    colour_flow,
    depth_colour_bar,
    flow_wheel,
    sequence_panels,
    visualize,
)
from pfp_rl.models import ModelIO, build_model

matplotlib.use("Agg")
CFG = PFPConfig.preset("debug")


class _ScriptedModel(torch.nn.Module):
    """Stands in for a PFPModel: every sample predicts ``prediction`` (segmentation, depth, flow [N_f, ...])."""

    def __init__(self, config: PFPConfig, prediction: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.config, self.prediction = config, prediction
        self.io = ModelIO.of(config)
        self.weight = torch.nn.Parameter(torch.zeros(()))  # sequence_panels reads the device from it

    def with_latent_source(self, source: str) -> "_ScriptedModel":
        return self

    def forward(self, batch: TensorDict) -> TensorDict:
        k = batch.shape[0]
        logits = torch.nn.functional.one_hot(self.prediction["segmentation"], self.config.data.num_classes)
        out = {keys.PRED_SEGMENTATION: logits.movedim(-1, -3).float(), keys.PRED_DEPTH: self.prediction["depth"],
               keys.PRED_FLOW: self.prediction["flow"]}
        return batch.update({key: v.expand(k, 1, *v.shape) for key, v in out.items()})


def _future(sequence: TensorDict) -> dict[str, torch.Tensor]:
    t, n_f = CFG.data.present_index, CFG.data.future_frames
    fut = slice(t + 1, t + 1 + n_f)
    return {"segmentation": sequence.get(keys.SEGMENTATION)[fut], "depth": sequence.get(keys.DEPTH)[fut],
            "depth_valid": sequence.get(keys.DEPTH_VALID)[fut], "flow": sequence.get(keys.FLOW)[fut],
            "flow_valid": sequence.get(keys.FLOW_VALID)[fut]}


def _rows(panels: dict) -> dict[str, list]:
    return dict(panels["rows"])


# -- one palette, one legend ------------------------------------------------------------------------------


def test_the_palette_follows_the_classes_of_the_rasteriser():
    assert tuple(CLASS_COLOURS) == CLASSES
    assert np.array_equal(colour_classes(torch.arange(len(CLASSES)).reshape(2, 3)).reshape(-1, 3), PALETTE)


def test_the_legend_holds_every_class_with_its_palette_colour():
    entries = legend_entries(invalid=True)
    assert [name for name, _ in entries] == [c.replace("_", " ").replace("off road", "off-road") for c in CLASSES] + [
        INVALID_LABEL]
    assert np.array_equal(np.stack([rgb for _, rgb in entries]), np.concatenate([PALETTE, INVALID_COLOUR[None]]))
    handles = legend_handles(invalid=True)
    assert [h.get_label() for h in handles] == [name for name, _ in entries]
    assert np.allclose([h.get_facecolor()[:3] for h in handles], np.stack([rgb for _, rgb in entries]) / 255)


def test_invalid_pixels_have_a_colour_no_class_depth_or_flow_uses():
    labels = torch.tensor([[-1, 0, 5]])
    assert np.array_equal(colour_classes(labels)[0, 0], INVALID_COLOUR)
    assert not (PALETTE == INVALID_COLOUR).all(1).any()
    depth = colour_depth(torch.linspace(0.1, 300, 4096).view(1, 64, 64), max_depth=300.0).reshape(-1, 3)
    flow = flow_wheel(65).reshape(-1, 3)
    assert not (depth == INVALID_COLOUR).all(1).any() and not (flow == INVALID_COLOUR).all(1).any()


def test_more_classes_than_the_palette_keep_the_first_colours():
    palette = class_palette(8)
    assert palette.shape == (8, 3) and np.array_equal(palette[:6], PALETTE) and len(np.unique(palette, axis=0)) == 8
    with pytest.raises(ValueError, match="num_classes is 6"):
        colour_classes(torch.tensor([[6]]))


# -- depth and flow ---------------------------------------------------------------------------------------


def test_depth_is_bright_near_and_matches_its_colour_bar():
    near, far = colour_depth(torch.tensor([[[1.0, 40.0]]]), max_depth=40.0)[0]
    assert near.sum() > far.sum()
    fig = matplotlib.pyplot.figure()
    bar = depth_colour_bar(fig, 40.0, cax=fig.add_axes([0, 0, 0.1, 1]))
    assert np.array_equal(bar.mappable.to_rgba(np.array([1.0, 40.0]), bytes=True)[:, :3], np.stack([near, far]))
    assert [t.get_text() for t in bar.ax.get_yticklabels()] == ["0.5", "1", "2", "5", "10", "20"]
    matplotlib.pyplot.close(fig)


def test_flow_colour_wheel():
    flow = torch.zeros(2, 4, 4)
    flow[0, :, 2:] = 3.0
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    valid[0, 0, 0] = False
    rgb = colour_flow(flow, valid, max_flow=3.0)
    assert (rgb[1, 0] == 255).all()  # no motion: white
    assert not (rgb[1, 3] == 255).all()  # full motion: saturated
    assert np.array_equal(rgb[0, 0], INVALID_COLOUR)
    wheel = flow_wheel(65)
    assert (wheel[32, 32] == 255).all() and (wheel[0, 0] == 255).all()  # still at the centre, white outside
    assert np.array_equal(wheel[32, 61], colour_flow(torch.tensor([1.0, 0.0]).view(2, 1, 1), max_flow=1.0)[0, 0])


def test_truth_and_prediction_share_one_depth_scale_and_one_mask():
    """A perfect prediction is drawn pixel for pixel like the truth; invalid pixels in the invalid colour."""
    sequence = random_batch(CFG, 1)[0]
    future = _future(sequence)
    panels = sequence_panels(_ScriptedModel(CFG, future), sequence, num_samples=2, baseline=False)
    rows, t = _rows(panels), CFG.data.present_index
    for task in ("segmentation", "depth", "flow"):
        truth, sample = rows[f"truth: {task}"][t + 1:], rows[f"sample 2: {task}"][t + 1:]
        assert all(np.array_equal(a, b) for a, b in zip(truth, sample)), task
    truth_depth = np.stack(rows["truth: depth"])
    invalid = ~sequence.get(keys.DEPTH_VALID)[:, 0].numpy()
    assert invalid.any() and (truth_depth[invalid] == INVALID_COLOUR).all()
    assert not (truth_depth[~invalid] == INVALID_COLOUR).all(-1).any()
    deepest = float(sequence.get(keys.DEPTH)[sequence.get(keys.DEPTH_VALID)].max())
    assert panels["max_depth"] == pytest.approx(deepest)
    assert panels["scores"]["sample 1"] == pytest.approx({"segmentation": 1.0, "depth": 0.0, "flow": 0.0}, abs=1e-6)


def test_a_wrong_prediction_is_masked_like_the_truth():
    sequence = random_batch(CFG, 1)[0]
    future = _future(sequence)
    wrong = dict(future, depth=torch.full_like(future["depth"], 3.0), flow=torch.zeros_like(future["flow"]))
    panels = sequence_panels(_ScriptedModel(CFG, wrong), sequence, num_samples=1, baseline=False)
    rows, t = _rows(panels), CFG.data.present_index
    depth, flow = np.stack(rows["sample 1: depth"][t + 1:]), np.stack(rows["sample 1: flow"][t + 1:])
    depth_invalid, flow_invalid = ~future["depth_valid"][:, 0].numpy(), ~future["flow_valid"][:, 0].numpy()
    assert (depth[depth_invalid] == INVALID_COLOUR).all() and (flow[flow_invalid] == INVALID_COLOUR).all()
    three_metres = colour_depth(torch.full((1, 1, 1), 3.0), max_depth=panels["max_depth"])[0, 0]
    assert (depth[~depth_invalid] == three_metres).all()


# -- scores beside each sample ----------------------------------------------------------------------------


def test_the_scores_on_the_figure_are_pfp_rl_metrics_of_the_same_arrays(tmp_path, monkeypatch):
    sequence = random_batch(CFG, 1)[0]
    future = _future(sequence)
    g = torch.Generator().manual_seed(1)
    guess = {"segmentation": torch.randint(0, CFG.data.num_classes, future["segmentation"].shape, generator=g),
             "depth": torch.rand(future["depth"].shape, generator=g) * 20 + 1,
             "flow": torch.randn(future["flow"].shape, generator=g)}
    panels = sequence_panels(_ScriptedModel(CFG, guess), sequence, num_samples=1)
    k, t, n_f = CFG.data.num_classes, CFG.data.present_index, CFG.data.future_frames
    expected = {"segmentation": float(iou(guess["segmentation"], future["segmentation"], k)[1]),
                "depth": float(silog_per_image(guess["depth"], future["depth"], future["depth_valid"]).mean()),
                "flow": float(epe_per_image(guess["flow"], future["flow"], future["flow_valid"]).mean())}
    assert panels["scores"]["sample 1"] == pytest.approx(expected, rel=1e-6)
    repeat = {task: v[0] for task, v in repeat_frame(sequence.unsqueeze(0), present_index=t, future_frames=n_f).items()}
    expected_repeat = float(silog_per_image(repeat["depth"], future["depth"], future["depth_valid"]).mean())
    assert panels["scores"]["repeat frame"]["depth"] == pytest.approx(expected_repeat, rel=1e-6)
    warped = constant_motion(sequence.unsqueeze(0), present_index=t, future_frames=n_f)["segmentation"][0]
    assert panels["scores"]["constant motion"]["segmentation"] == pytest.approx(
        float(iou(warped, future["segmentation"], k)[1]), rel=1e-6)

    notes = dict(zip([name for name, _ in panels["rows"]], panels["notes"]))
    assert notes["sample 1: segmentation"][0].startswith(f"IoU {expected['segmentation']:.3f}   (repeat frame ")
    depth_note = f"SILog {expected['depth']:.3f}   (repeat frame {expected_repeat:.3f})"
    assert notes["sample 1: depth"][0].startswith(depth_note)
    assert notes["sample 1: flow"][0].startswith(f"EPE {expected['flow']:.2f} px")
    beats = expected["depth"] < expected_repeat
    assert notes["sample 1: depth"][1] == (visualize_module._BETTER if beats else visualize_module._WORSE)

    drawn: list[str] = []
    close = matplotlib.pyplot.close
    monkeypatch.setattr(matplotlib.pyplot, "close", lambda fig: (drawn.extend(
        t.get_text() for t in fig.findobj(matplotlib.text.Text)), close(fig)))
    visualize(_ScriptedModel(CFG, guess), [sequence.unsqueeze(0)], tmp_path, sequences=1, num_samples=1, gif=False)
    assert {text for text, _ in panels["notes"] if text} <= set(drawn)
    assert {name for name, _ in legend_entries(invalid=True)} <= set(drawn)


# -- files ------------------------------------------------------------------------------------------------


def test_visualize_writes_png_and_a_labelled_gif(tmp_path):
    batch = random_batch(CFG, 2)
    paths = visualize(build_model(CFG), [batch], tmp_path, sequences=2, num_samples=2)
    assert [p.name for p in paths] == ["sequence_0.png", "sequence_1.png"]
    image = imageio.imread(paths[0])
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300
    gif = imageio.mimread(tmp_path / "sequence_0.gif")
    assert len(gif) == CFG.data.sequence_length
    first, second = (np.asarray(f)[:15, :, :3] for f in gif[:2])  # the caption line: time and frame
    assert not np.array_equal(first, second)
    legend = np.asarray(gif[0])[-30:, :, :3].reshape(-1, 3)
    assert all((legend == rgb).all(1).any() for rgb in PALETTE)  # each class swatch in its exact colour


def test_the_constant_motion_baseline_is_one_more_row():
    sequence = random_batch(CFG, 1)[0]
    model = build_model(CFG)
    with_row = sequence_panels(model, sequence, num_samples=2)
    without = sequence_panels(model, sequence, num_samples=2, baseline=False)
    assert len(with_row["rows"]) == len(without["rows"]) + 1 and with_row["header_rows"] == 5
    name, panels = with_row["rows"][4]
    assert name == "constant motion: segmentation"
    t, n_f = CFG.data.present_index, CFG.data.future_frames
    warped = constant_motion(sequence.unsqueeze(0), present_index=t, future_frames=n_f)["segmentation"][0]
    assert panels[: t + 1] == [None] * (t + 1)
    assert np.array_equal(panels[-1], colour_classes(warped[-1], CFG.data.num_classes))
