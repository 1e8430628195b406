"""Pictures of sampled futures, like the paper's Figs. 4 and 5.

For each sequence, :func:`visualize` writes ``sequence_<i>.png``: columns are frames (T past, then
N_f future); rows are the input images, the ground truth (segmentation in a fixed palette, depth,
flow as a colour wheel), the constant-motion baseline's future segmentation (the present labels warped
along the last observed flow, no learning: :func:`pfp_rl.baselines.constant_motion`; optional), then K
futures sampled from the present distribution (segmentation, depth, flow each), with the present distribution's differential entropy in the title. ``sequence_<i>.gif``
animates the same over time. Colours: depth is log-scaled (near = bright), flow hue is direction
and saturation is magnitude (white = still), invalid pixels are black.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from tensordict import TensorDictBase

from pfp_rl import keys
from pfp_rl.baselines import constant_motion
from pfp_rl.metrics import differential_entropy
from pfp_rl.model import PFPModel

__all__ = ["PALETTE", "colour_segmentation", "colour_depth", "colour_flow", "visualize", "sequence_panels"]

PALETTE = np.array(
    [[46, 92, 46],      # off-road
     [110, 110, 116],   # road
     [245, 245, 235],   # lane marking
     [220, 50, 47],     # other vehicle
     [38, 139, 210],    # ego
     [181, 137, 0]],    # obstacle
    dtype=np.uint8,
)
"""RGB of each class of ``pfp_rl.envs.bev.CLASSES``; further classes get tab20 colours."""


def _palette(num_classes: int) -> np.ndarray:
    if num_classes <= len(PALETTE):
        return PALETTE[:num_classes]
    import matplotlib

    extra = (np.array([matplotlib.colormaps["tab20"](i % 20)[:3] for i in range(num_classes - len(PALETTE))])
             * 255).astype(np.uint8)
    return np.concatenate([PALETTE, extra])


def colour_segmentation(labels: torch.Tensor, num_classes: int) -> np.ndarray:
    """Class indices [H, W] -> RGB uint8 [H, W, 3] in the fixed palette (negative = black)."""
    lab = labels.cpu().numpy().astype(np.int64)
    rgb = _palette(num_classes)[np.clip(lab, 0, num_classes - 1)]
    rgb[lab < 0] = 0
    return rgb


def colour_depth(depth: torch.Tensor, valid: torch.Tensor | None = None, *, max_depth: float = 50.0) -> np.ndarray:
    """Depth [1, H, W] -> RGB uint8 [H, W, 3], log scale from 0.5 m to ``max_depth``, near = bright."""
    import matplotlib

    d = depth.detach().cpu().float().numpy()[0]
    x = (np.log(np.clip(d, 0.5, max_depth)) - np.log(0.5)) / (np.log(max_depth) - np.log(0.5))
    rgb = (matplotlib.colormaps["magma"](1.0 - x)[..., :3] * 255).astype(np.uint8)
    if valid is not None:
        rgb[~valid.cpu().numpy()[0].astype(bool)] = 0
    return rgb


def colour_flow(flow: torch.Tensor, valid: torch.Tensor | None = None, *, max_flow: float | None = None) -> np.ndarray:
    """Flow [2, H, W] (pixels) -> RGB uint8 [H, W, 3]: hue = direction, saturation = magnitude / max_flow."""
    from matplotlib.colors import hsv_to_rgb

    f = flow.detach().cpu().float().numpy()
    mag = np.hypot(f[0], f[1])
    scale = max_flow if max_flow else max(float(np.percentile(mag, 99)), 1e-3)
    hsv = np.stack([(np.arctan2(-f[1], -f[0]) / np.pi + 1) / 2, np.clip(mag / scale, 0, 1), np.ones_like(mag)], -1)
    rgb = (hsv_to_rgb(hsv) * 255).astype(np.uint8)
    if valid is not None:
        rgb[~valid.cpu().numpy()[0].astype(bool)] = 0
    return rgb


def sequence_panels(model: PFPModel, sequence: TensorDictBase, *, num_samples: int = 3,
                    baseline: bool = True) -> dict:
    """Coloured panels of one sequence (batch ``[]``, entries ``[S, ...]``) and K sampled futures.

    With ``baseline`` (and at least 2 past frames), one row more after the truth: the constant-motion
    baseline's future segmentation.

    Returns ``{"rows": [(name, [panel or None per frame])], "header_rows": rows before the samples,
    "entropy": float | None, "times": [s]}``.
    """
    config = model.config
    data = config.data
    t, n_f, k = data.present_index, data.future_frames, data.num_classes
    s = data.sequence_length
    present = model.with_latent_source("present").eval()
    batch = sequence.unsqueeze(0).to(next(model.parameters()).device)
    with torch.no_grad():
        out = present(batch.expand(num_samples, 1).clone(False))
    seq = sequence.cpu()
    max_depth = float(seq.get(keys.DEPTH)[seq.get(keys.DEPTH_VALID)].max()) if seq.get(keys.DEPTH_VALID).any() else 50.0
    max_flow = max(float(torch.linalg.vector_norm(seq.get(keys.FLOW), dim=-3).quantile(0.99)), 1.0)
    frames = range(s)
    rows = [("input", [seq.get(keys.PIXELS)[i].permute(1, 2, 0).numpy() for i in frames]),
            ("truth: segmentation", [colour_segmentation(seq.get(keys.SEGMENTATION)[i], k) for i in frames]),
            ("truth: depth", [colour_depth(seq.get(keys.DEPTH)[i], seq.get(keys.DEPTH_VALID)[i], max_depth=max_depth)
                              for i in frames]),
            ("truth: flow", [colour_flow(seq.get(keys.FLOW)[i], seq.get(keys.FLOW_VALID)[i], max_flow=max_flow)
                             for i in frames])]
    blank: list[np.ndarray | None] = [None] * (t + 1)
    if baseline and t >= 1:
        warped = constant_motion(seq.unsqueeze(0), present_index=t, future_frames=n_f)["segmentation"][0]
        rows.append(("constant motion (baseline, no learning): segmentation",
                     blank + [colour_segmentation(warped[i], k) for i in range(n_f)]))
    header_rows = len(rows)
    seg = out.get(keys.PRED_SEGMENTATION).argmax(-3).cpu()  # [K, 1, N_f, H, W]
    depth, flow = out.get(keys.PRED_DEPTH).cpu(), out.get(keys.PRED_FLOW).cpu()
    for j in range(num_samples):
        rows.append((f"sample {j + 1}: segmentation", blank + [colour_segmentation(seg[j, 0, i], k) for i in range(n_f)]))
        rows.append((f"sample {j + 1}: depth", blank + [colour_depth(depth[j, 0, i], max_depth=max_depth)
                                                       for i in range(n_f)]))
        rows.append((f"sample {j + 1}: flow", blank + [colour_flow(flow[j, 0, i], max_flow=max_flow)
                                                      for i in range(n_f)]))
    entropy = None
    if keys.PRESENT_SCALE in out.keys(include_nested=True):
        entropy = float(differential_entropy(out.get(keys.PRESENT_SCALE)[0, 0]))
    return {"rows": rows, "header_rows": header_rows, "entropy": entropy, "times": [(i - t) / 5.0 for i in frames]}


def _grid(rows: list[tuple[str, list]], h: int, w: int, pad: int = 2) -> np.ndarray:
    n_rows, n_cols = len(rows), len(rows[0][1])
    grid = np.full((n_rows * (h + pad) + pad, n_cols * (w + pad) + pad, 3), 255, np.uint8)
    for r, (_, panels) in enumerate(rows):
        for c, panel in enumerate(panels):
            if panel is not None:
                y, x = pad + r * (h + pad), pad + c * (w + pad)
                grid[y : y + h, x : x + w] = panel
    return grid


def _save_png(panels: dict, path: Path, title: str, h: int, w: int, pad: int = 2) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = _grid(panels["rows"], h, w, pad)
    scale = max(1.0, 48 / h)  # small debug frames are drawn larger
    fig_w, fig_h = grid.shape[1] * scale / 100 + 2.2, grid.shape[0] * scale / 100 + 0.9
    fig, ax = plt.subplots(figsize=(fig_w, fig_h), dpi=100)
    ax.imshow(grid, interpolation="nearest")
    ax.set_yticks([pad + r * (h + pad) + h / 2 for r in range(len(panels["rows"]))],
                  [name for name, _ in panels["rows"]], fontsize=8)
    ax.set_xticks([pad + c * (w + pad) + w / 2 for c in range(len(panels["times"]))],
                  [f"{x:+.1f}s" if x else "now" for x in panels["times"]], fontsize=7)
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _save_gif(panels: dict, path: Path, h: int, w: int, *, upscale: int = 2) -> None:
    """One frame per time step: truth (and the baseline) on top, one sampled future per row below."""
    import imageio.v2 as imageio

    rows, top = panels["rows"], panels["header_rows"]
    groups = [rows[0:top]] + [rows[top + 3 * j : top + 3 + 3 * j] for j in range((len(rows) - top) // 3)]
    frames = []
    for c in range(len(panels["times"])):
        layout = [[panel[c] for _, panel in group] for group in groups]
        width = max(len(r) for r in layout)
        layout = [r + [None] * (width - len(r)) for r in layout]
        grid = _grid([("", r) for r in layout], h, w)
        frames.append(np.kron(grid, np.ones((upscale, upscale, 1), np.uint8)))
    imageio.mimsave(path, frames, duration=0.4, loop=0)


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
    h, w = model.config.data.image_size
    written: list[Path] = []
    for batch in batches:
        for row in range(batch.shape[0]):
            if len(written) >= sequences:
                return written
            panels = sequence_panels(model, batch[row], num_samples=num_samples, baseline=baseline)
            i = len(written)
            entropy = "" if panels["entropy"] is None else f", present entropy {panels['entropy']:.2f} nats"
            title = f"sequence {i}: {num_samples} sampled futures{entropy}"
            path = out_dir / f"sequence_{i}.png"
            _save_png(panels, path, title, h, w)
            if gif:
                _save_gif(panels, out_dir / f"sequence_{i}.gif", h, w)
            written.append(path)
    return written
