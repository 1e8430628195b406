"""Pictures of sampled futures, like the paper's Figs. 4 and 5.

For each sequence, :func:`visualize` writes ``sequence_<i>.png``: columns are frames (T past, then
N_f future); rows are the input images, the ground truth (segmentation, depth, flow), the
constant-motion baseline's future segmentation (the present labels warped along the last observed
flow, no learning: :func:`pfp_rl.evaluation.baselines.constant_motion`; optional), then K futures sampled from
the present distribution (segmentation, depth, flow each). Beside every future row is its score
against the truth over the N_f future frames, as ``pfp-rl eval`` computes it (mean IoU pooled over
the frames, SILog and EPE per frame then averaged), and Repeat frame's, in green where the row beats
Repeat frame and red where it does not. On the right are the keys: the class legend
(:mod:`pfp_rl.evaluation.palette`), the depth colour bar in metres and the flow colour wheel. The title holds
the present distribution's differential entropy. ``sequence_<i>.gif`` animates the same over time,
with titled panels, the time of each frame and the scores.

Colours: segmentation in the palette of :mod:`pfp_rl.evaluation.palette`; depth log-scaled from 0.5 m to the
sequence's farthest visible depth, near = bright, one scale for truth and predictions; flow hue =
direction, saturation = magnitude (white = still), one scale. Pixels where the truth has no value
(depth not visible, flow invalid) are drawn in ``pfp_rl.evaluation.palette.INVALID_COLOUR``, in the truth and in
every prediction: a prediction is shown where it is scored.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from tensordict import TensorDictBase

from pfp_rl import keys
from pfp_rl.evaluation import video
from pfp_rl.evaluation.baselines import constant_motion, repeat_frame
from pfp_rl.evaluation.metrics import PERCEPTION_TASKS, differential_entropy, epe_per_image, iou, silog_per_image
from pfp_rl.evaluation.palette import INVALID_COLOUR, colour_classes, legend_handles
from pfp_rl.models.pfp_model import PFPModel

__all__ = ["MIN_DEPTH", "colour_depth", "colour_flow", "flow_wheel", "depth_colour_bar", "future_scores",
           "score_note", "sequence_panels", "visualize"]

MIN_DEPTH = 0.5
"""Nearest depth of the colour scale (m); nearer depths get its colour."""
_DEPTH_COLOURMAP = "magma_r"  # near = bright
_SCORES = {"segmentation": ("IoU", "{:.3f}", +1), "depth": ("SILog", "{:.3f}", -1), "flow": ("EPE", "{:.2f} px", -1)}
"""Per task: the score's name, its format and +1 if higher is better, -1 if lower is."""
_BETTER, _WORSE = "#1a7f37", "#c62828"


def _mask_invalid(rgb: np.ndarray, valid: torch.Tensor | None) -> np.ndarray:
    """``rgb`` [H, W, 3] with the pixels where ``valid`` [1, H, W] is False in the invalid colour."""
    if valid is not None:
        rgb[~valid.cpu().numpy()[0].astype(bool)] = INVALID_COLOUR
    return rgb


def _depth_norm(max_depth: float):
    from matplotlib.colors import LogNorm

    return LogNorm(vmin=MIN_DEPTH, vmax=max(max_depth, 2 * MIN_DEPTH), clip=True)


def colour_depth(depth: torch.Tensor, valid: torch.Tensor | None = None, *, max_depth: float = 50.0) -> np.ndarray:
    """Depth in metres -> RGB, log scale from ``MIN_DEPTH`` to ``max_depth``, near = bright.

    The scale is :func:`depth_colour_bar`'s; pixels where ``valid`` is False get the invalid colour.

    Shapes:
        depth [1, H, W] float, valid [1, H, W] bool -> [H, W, 3] uint8
    """
    import matplotlib

    norm = _depth_norm(max_depth)
    d = np.clip(depth.detach().cpu().float().numpy()[0], norm.vmin, norm.vmax)
    rgb = (matplotlib.colormaps[_DEPTH_COLOURMAP](norm(d))[..., :3] * 255).astype(np.uint8)
    return _mask_invalid(rgb, valid)


def depth_colour_bar(fig, max_depth: float, **placement):
    """Draw the depth colour bar of :func:`colour_depth` (metres, log scale) into ``fig``; returns the colorbar.

    Args:
        placement: where, as for ``fig.colorbar``: ``cax=`` an axes to fill, or ``ax=`` axes to take room from.
    """
    import matplotlib

    norm = _depth_norm(max_depth)
    bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=_DEPTH_COLOURMAP), **placement)
    ticks = [t for t in (0.5, 1, 2, 5, 10, 20, 50, 100, 200) if norm.vmin <= t <= norm.vmax]
    bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
    bar.minorticks_off()
    bar.ax.tick_params(labelsize=7)
    bar.set_label("depth (m), near = bright", fontsize=8)
    return bar


def colour_flow(flow: torch.Tensor, valid: torch.Tensor | None = None, *, max_flow: float | None = None) -> np.ndarray:
    """Flow in pixels -> RGB: hue = direction, saturation = magnitude / ``max_flow`` (white = still).

    ``max_flow`` defaults to the 99th percentile of the magnitude; pixels where ``valid`` is False
    get the invalid colour.

    Shapes:
        flow [2, H, W] float (x, y), valid [1, H, W] bool -> [H, W, 3] uint8
    """
    from matplotlib.colors import hsv_to_rgb

    f = flow.detach().cpu().float().numpy()
    mag = np.hypot(f[0], f[1])
    scale = max_flow if max_flow else max(float(np.percentile(mag, 99)), 1e-3)
    hsv = np.stack([(np.arctan2(-f[1], -f[0]) / np.pi + 1) / 2, np.clip(mag / scale, 0, 1), np.ones_like(mag)], -1)
    rgb = (hsv_to_rgb(hsv) * 255).astype(np.uint8)
    return _mask_invalid(rgb, valid)


def flow_wheel(size: int = 65) -> np.ndarray:
    """The key of :func:`colour_flow`: the pixel at offset (x, y) from the centre has the colour of a flow
    (x, y); the rim is the full scale ``max_flow``; outside the disc is white.

    Shapes:
        -> [size, size, 3] uint8
    """
    offset = torch.linspace(-1.1, 1.1, size)  # a white margin around the disc
    y, x = torch.meshgrid(offset, offset, indexing="ij")
    rgb = colour_flow(torch.stack([x, y]), max_flow=1.0)
    rgb[x.square() + y.square() > 1] = 255
    return rgb


def future_scores(prediction: dict[str, torch.Tensor], truth: dict[str, torch.Tensor], num_classes: int
                  ) -> dict[str, float]:
    """Scores of one predicted future against the truth, as ``pfp-rl eval`` computes them.

    ``segmentation``: mean IoU pooled over the frames (pixels with a label >= 0); ``depth``: SILog
    of each frame, averaged over the frames with valid pixels; ``flow``: EPE (pixels) likewise. NaN
    where no frame has a valid pixel.

    Shapes:
        prediction: segmentation [N_f, H, W] int, depth [N_f, 1, H, W], flow [N_f, 2, H, W];
        truth: the same keys plus depth_valid [N_f, 1, H, W], flow_valid [N_f, 1, H, W] bool
    """
    labelled = truth["segmentation"] >= 0
    seg = iou(prediction["segmentation"].long(), truth["segmentation"].clamp_min(0), num_classes, valid=labelled)[1]
    depth = silog_per_image(prediction["depth"], truth["depth"], truth["depth_valid"]).nanmean()
    flow = epe_per_image(prediction["flow"], truth["flow"], truth["flow_valid"]).nanmean()
    return {"segmentation": float(seg), "depth": float(depth), "flow": float(flow)}


def _score_text(task: str, score: float) -> str:
    """``"IoU 0.612"``, ``"SILog 0.310"``, ``"EPE 1.23 px"``; ``"IoU n/a"`` for NaN (no valid pixels)."""
    name, fmt, _ = _SCORES[task]
    return f"{name} n/a" if math.isnan(score) else f"{name} {fmt.format(score)}"


def _beats(task: str, score: float, repeat: float) -> bool | None:
    """Whether ``score`` is better than Repeat frame's ``repeat`` (None if either is NaN)."""
    if math.isnan(score) or math.isnan(repeat):
        return None
    return _SCORES[task][2] * (score - repeat) > 0


def score_note(task: str, score: float, repeat: float, *, detail: str = "") -> tuple[str, str | None]:
    """The text beside a row of ``task`` (then ``detail``) and its colour (green: beats Repeat frame, red: does
    not, None: n/a)."""
    beats = _beats(task, score, repeat)
    text = f"{_score_text(task, score)}   (repeat frame {_score_text(task, repeat).split(' ', 1)[1]}){detail}"
    return text, None if beats is None else _BETTER if beats else _WORSE


def _depth_ratio_note(depth: torch.Tensor, truth: dict[str, torch.Tensor]) -> str:
    """The median of predicted / true depth over the valid pixels: SILog ignores a wrong scale, the colours don't.

    Shapes:
        depth [N_f, 1, H, W], truth depth and depth_valid [N_f, 1, H, W] -> text
    """
    valid = truth["depth_valid"]
    if not valid.any():
        return ""
    return f"; median predicted / true depth {float((depth[valid] / truth['depth'][valid]).median()):.2g}"


def _truth(seq: TensorDictBase, frames: slice) -> dict[str, torch.Tensor]:
    """The labels of ``frames`` of one sequence [S, ...]: segmentation, depth, flow and their valid masks."""
    return {"segmentation": seq.get(keys.SEGMENTATION)[frames], "depth": seq.get(keys.DEPTH)[frames],
            "depth_valid": seq.get(keys.DEPTH_VALID)[frames].bool(), "flow": seq.get(keys.FLOW)[frames],
            "flow_valid": seq.get(keys.FLOW_VALID)[frames].bool()}


def _coloured_rows(name: str, labels: dict[str, torch.Tensor], truth: dict[str, torch.Tensor], *, tasks, lead: int,
                   num_classes: int, max_depth: float, max_flow: float) -> list[tuple[str, list]]:
    """Rows ``"{name}: {task}"`` of N frames, masked where ``truth`` has no value, after ``lead`` blanks."""
    n = labels["segmentation"].shape[0]
    colour = {
        "segmentation": lambda i: colour_classes(labels["segmentation"][i], num_classes),
        "depth": lambda i: colour_depth(labels["depth"][i], truth["depth_valid"][i], max_depth=max_depth),
        "flow": lambda i: colour_flow(labels["flow"][i], truth["flow_valid"][i], max_flow=max_flow),
    }
    return [(f"{name}: {task}", [None] * lead + [colour[task](i) for i in range(n)]) for task in tasks]


def sequence_panels(model: PFPModel, sequence: TensorDictBase, *, num_samples: int = 3,
                    baseline: bool = True) -> dict:
    """Coloured panels of one sequence (batch ``[]``, entries ``[S, ...]``), K sampled futures and their scores.

    With ``baseline`` (and at least 2 past frames), one row more after the truth: the constant-motion
    baseline's future segmentation.

    Returns ``{"rows": [(name, [panel [H, W, 3] uint8 or None per frame])], "notes": [(text, colour)
    per row: the row's score against Repeat frame's, ("", None) for rows without one], "header_rows":
    rows before the samples, "scores": {"repeat frame" | "constant motion" | "sample j": scores of
    :func:`future_scores`}, "entropy": float | None, "times": [s per frame], "max_depth": m,
    "max_flow": px}``.
    """
    data = model.io.data
    t, n_f, k = data.present_index, data.future_frames, data.num_classes
    present = model.with_latent_source("present").eval()
    with torch.no_grad():
        out = present(sequence.unsqueeze(0).to(next(model.parameters()).device).expand(num_samples, 1).clone(False))
    seq = sequence.cpu()
    everything, future = _truth(seq, slice(None)), _truth(seq, slice(t + 1, t + 1 + n_f))
    visible = everything["depth"][everything["depth_valid"]]
    scale = dict(num_classes=k, max_depth=float(visible.max()) if visible.numel() else 50.0,
                 max_flow=max(float(torch.linalg.vector_norm(everything["flow"], dim=-3).quantile(0.99)), 1.0))
    tasks = PERCEPTION_TASKS
    rows = [("input", [seq.get(keys.PIXELS)[i].permute(1, 2, 0).numpy() for i in range(data.sequence_length)])]
    rows += _coloured_rows("truth", everything, everything, tasks=tasks, lead=0, **scale)
    notes: list[tuple[str, str | None]] = [("", None)] * len(rows)
    scores = {"repeat frame": future_scores(_first(repeat_frame(seq.unsqueeze(0), present_index=t,
                                                                 future_frames=n_f)), future, k)}
    futures = []
    if baseline and t >= 1:
        futures.append(("constant motion", _first(constant_motion(seq.unsqueeze(0), present_index=t,
                                                                   future_frames=n_f)), ("segmentation",)))
    header_rows = len(rows) + len(futures)
    sampled = {"segmentation": out.get(keys.PRED_SEGMENTATION).argmax(-3), "depth": out.get(keys.PRED_DEPTH),
               "flow": out.get(keys.PRED_FLOW)}
    futures += [(f"sample {j + 1}", {task: v[j, 0].cpu() for task, v in sampled.items()}, tasks)
                for j in range(num_samples)]
    for name, prediction, drawn in futures:
        scores[name] = future_scores(prediction, future, k)
        rows += _coloured_rows(name, prediction, future, tasks=drawn, lead=t + 1, **scale)
        notes += [score_note(task, scores[name][task], scores["repeat frame"][task],
                             detail=_depth_ratio_note(prediction["depth"], future) if task == "depth" else "")
                  for task in drawn]
    entropy = None
    if keys.PRESENT_SCALE in out.keys(include_nested=True):
        entropy = float(differential_entropy(out.get(keys.PRESENT_SCALE)[0, 0]))
    return {"rows": rows, "notes": notes, "header_rows": header_rows, "scores": scores, "entropy": entropy,
            "times": [(i - t) / data.frame_rate for i in range(data.sequence_length)],
            "max_depth": scale["max_depth"], "max_flow": scale["max_flow"]}


def _first(prediction: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The first sequence of a baseline's ``[B, N_f, ...]`` prediction."""
    return {task: v[0] for task, v in prediction.items()}


def _grid(rows: list[tuple[str, list]], h: int, w: int, pad: int = 2) -> np.ndarray:
    """Panels [h, w, 3] (or None: white) of each row and column on a white grid, ``pad`` pixels apart."""
    n_rows, n_cols = len(rows), len(rows[0][1])
    grid = np.full((n_rows * (h + pad) + pad, n_cols * (w + pad) + pad, 3), 255, np.uint8)
    for r, (_, panels) in enumerate(rows):
        for c, panel in enumerate(panels):
            if panel is not None:
                y, x = pad + r * (h + pad), pad + c * (w + pad)
                grid[y : y + h, x : x + w] = panel
    return grid


def _time_label(seconds: float) -> str:
    return f"{seconds:+.1f} s" if seconds else "now"


def _save_png(panels: dict, path: Path, title: str, h: int, w: int, *, num_classes: int, pad: int = 2) -> None:
    """The grid with row names on the left, the scores on the right and the keys beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = _grid(panels["rows"], h, w, pad)
    scale = max(1.0, 48 / h)  # small debug frames are drawn larger
    # The scores are texts right of the grid: widen the axes by their length (7 pt: ~4.3 px a character).
    band = (max(len(text) for text, _ in panels["notes"]) * 4.3 + 20) / scale
    grid_w, grid_h = (grid.shape[1] + band) * scale / 100, grid.shape[0] * scale / 100
    fig = plt.figure(figsize=(grid_w + 4.0, max(grid_h + 0.8, 5.5)), dpi=100, layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[grid_w + 2.2, 1.8])
    ax = left.subplots()
    ax.imshow(grid, interpolation="nearest")
    ax.set_xlim(-0.5, grid.shape[1] + band)
    centres = [pad + r * (h + pad) + h / 2 for r in range(len(panels["rows"]))]
    ax.set_yticks(centres, [name for name, _ in panels["rows"]], fontsize=8)
    ax.set_xticks([pad + c * (w + pad) + w / 2 for c in range(len(panels["times"]))],
                  [_time_label(x) for x in panels["times"]], fontsize=7)
    for y, (text, colour) in zip(centres, panels["notes"]):
        ax.text(grid.shape[1] + 4 * pad, y, text, fontsize=7, va="center", color=colour or "black")
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    ax.set_title(title, fontsize=10, x=grid.shape[1] / 2 / (grid.shape[1] + band))  # centred on the grid
    _draw_keys(right, panels, num_classes)
    fig.savefig(path)
    plt.close(fig)


def _draw_keys(fig, panels: dict, num_classes: int) -> None:
    """The class legend, the depth colour bar and the flow colour wheel, top to bottom, in ``fig``."""
    legend, depth, flow = fig.subplots(3, 1, height_ratios=[1.3, 1.6, 1.4])
    for ax in (legend, depth, flow):
        ax.axis("off")
    legend.legend(handles=legend_handles(num_classes, invalid=True), loc="center", fontsize=7,
                  title="segmentation", title_fontsize=8, frameon=False)
    depth_colour_bar(fig, panels["max_depth"], cax=depth.inset_axes([0.3, 0.02, 0.12, 0.96]))
    flow.imshow(flow_wheel(), interpolation="nearest")
    flow.set_title(f"flow: hue = direction,\nrim = {panels['max_flow']:.1f} px", fontsize=8)


def _gif_title(row_name: str) -> str:
    """A header row's name short enough for a panel title: "true depth", "constant motion"."""
    prefix, _, task = row_name.partition(": ")
    return f"true {task}" if prefix == "truth" else prefix


def _sample_line(name: str, scores: dict[str, float], repeat: dict[str, float]) -> str:
    """``"sample 1: IoU 0.612 (better) · SILog 0.310 (worse) · EPE 1.23 px (worse)"``, against Repeat frame."""
    verdicts = [(_score_text(task, v), _beats(task, v, repeat[task])) for task, v in scores.items()]
    return f"{name}: " + " · ".join(text if b is None else f"{text} ({'better' if b else 'worse'})"
                                    for text, b in verdicts)


def _gif_frames(panels: dict, title: str, *, factor: int) -> list[np.ndarray]:
    """One labelled frame per time step: caption, truth (and baseline) row, one row per sample, legend.

    Shapes:
        -> list (one per frame) of [H', W', 3] uint8
    """
    rows, top, scores = panels["rows"], panels["header_rows"], panels["scores"]
    h, w = rows[0][1][0].shape[:2]
    blank = np.full((h * factor, w * factor, 3), 255, np.uint8)
    repeat = scores["repeat frame"]
    repeat_line = "repeat frame (the present labels kept): " + " · ".join(
        _score_text(task, v) for task, v in repeat.items())
    samples = [(_sample_line(name, scores[name], repeat), rows[top + 3 * j: top + 3 * j + 3])
               for j, name in enumerate(n for n in scores if n.startswith("sample"))]
    scales = (f"depth: near = bright ({MIN_DEPTH:g}-{panels['max_depth']:.0f} m, log) · flow: hue = direction, "
              f"white = still, full colour = {panels['max_flow']:.1f} px")
    frames = []
    for c, seconds in enumerate(panels["times"]):
        def cell(panel: list) -> np.ndarray:
            return blank if panel[c] is None else video.upscale(panel[c], factor)

        truth = video.row([video.titled(cell(p), _gif_title(name)) for name, p in rows[:top]])
        width = truth.shape[1]
        body = [truth, video.text_line(repeat_line, width)]
        for line, sample_rows in samples:
            sample = video.row([video.titled(cell(p), task.split(": ")[1]) for task, p in sample_rows])
            body.append(video.column([video.text_line(line, width), sample], gap=0))
        when = "past" if seconds < 0 else "present" if seconds == 0 else "future"
        caption = f"{title} · {_time_label(seconds)} ({when}, frame {c + 1}/{len(panels['times'])})"
        frames.append(video.column([video.text_line(caption, width), *body, video.text_line(scales, width),
                                    video.legend_strip(width, invalid=True)]))
    return frames


def visualize(
    model: PFPModel,
    batches: Iterable[TensorDictBase],
    out_dir: str | Path,
    *,
    sequences: int = 3,
    num_samples: int = 3,
    gif: bool = True,
    baseline: bool = True,
) -> list[Path]:
    """Write a PNG (and a GIF) per sequence to ``out_dir``; returns the PNG paths.

    Args:
        model: any :class:`PFPModel` (a deterministic one gives identical samples).
        batches: ``[B]`` batches of sequences ``[B, S, ...]``; the first ``sequences`` rows are drawn.
        num_samples: K futures sampled from the present distribution.
        baseline: draw the constant-motion baseline's future segmentation as one more row.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = model.io.data
    h, w = data.image_size
    written: list[Path] = []
    for batch in batches:
        for row in range(batch.shape[0]):
            if len(written) >= sequences:
                return written
            panels = sequence_panels(model, batch[row], num_samples=num_samples, baseline=baseline)
            i = len(written)
            entropy = "" if panels["entropy"] is None else f", present entropy {panels['entropy']:.2f} nats"
            path = out_dir / f"sequence_{i}.png"
            _save_png(panels, path, f"sequence {i}: {num_samples} sampled futures{entropy}", h, w,
                      num_classes=data.num_classes)
            if gif:
                frames = _gif_frames(panels, f"sequence {i}", factor=video.panel_upscale(w))
                video.write_gif(out_dir / f"sequence_{i}.gif", frames, frame_ms=400, colours=96,
                                num_classes=data.num_classes)
            written.append(path)
    return written
