"""The paper's evaluation tables (section 4.2) for any checkpoint, per future horizon.

For every held-out sequence the model sees the T past frames and predicts N_f future frames:

- **Table 1** (future prediction): segmentation mean IoU (↑, pooled over the data set per horizon),
  depth SILog (↓, per image, averaged), flow EPE (↓, per image, averaged) and M_perception, the mean
  % improvement over *Repeat frame*, the baseline that repeats the present frame's labels for every
  future frame. Rows: the baselines of :mod:`pfp_rl.evaluation.baselines` (Repeat frame; constant motion, the
  present frame warped along its last observed flow; the warp along the true future flows, an oracle
  that uses future labels); the model with one latent sample from the present distribution;
  with the mean latent; best of N samples (per sequence and task, the sample closest to the truth
  over the whole future: an oracle that rewards covering the true future). Each row also has its
  M_perception against constant motion (``m_perception_vs_constant_motion``), a baseline that moves;
  the paper's M_perception against Repeat frame stays the headline.
- **Table 2** (DDM, ↓): ``min_s d(Y, S_s) - E[d(S, S')]`` over N samples, d = 1 - IoU, SILog, EPE.
- **Table 4** (control): speed and steering MAE balanced by steering bins, for the present frame
  and the control head's linear extrapolation to the next N_c - 1 frames.
- **The ego's forecast controls** (models with ``decoder.odometry_controls="predicted"``, our addition): the
  MAE of the speed and steering forecast for each future frame, beside the last applied ones held.

The static and deterministic baselines of the paper are other configs (``dynamics.model="static"``,
``distribution.probabilistic=False``): train them and evaluate their checkpoints the same way.
:func:`evaluate` returns a JSON-able dict; :func:`write_report` writes ``eval.json`` and ``eval.md``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from pfp_rl import keys
from pfp_rl.config.parts import DataConfig
from pfp_rl.evaluation.baselines import BASELINE_LABELS, BASELINES, repeat_frame
from pfp_rl.evaluation.markdown import markdown_table
from pfp_rl.evaluation.metrics import (
    PER_IMAGE_DISTANCES,
    PERCEPTION_TASKS,
    balanced_control_mae,
    differential_entropy,
    diversity_distance,
    epe_per_image,
    iou,
    m_perception,
    silog_per_image,
)
from pfp_rl.models.pfp_model import PFPModel
from pfp_rl.objectives.terms import extrapolate_control

__all__ = ["evaluate", "evaluate_checkpoint", "repeat_frame", "write_report", "format_markdown"]



def _per_image(distance, a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """A per-image distance on [B, N_f, ...] tensors (images folded into one batch dim): [B, N_f]."""
    b_, n_f = b.shape[:2]
    return distance(a.flatten(0, 1), b.flatten(0, 1), valid.flatten(0, 1)).view(b_, n_f)


def _distances(pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> torch.Tensor:
    """Per image distance of each task: [B, N_f, 3] (1 - IoU, SILog, EPE); NaN without valid pixels."""
    return torch.stack([_per_image(PER_IMAGE_DISTANCES[task], pred[task], target[task], target[f"{task}_valid"])
                        for task in PERCEPTION_TASKS], -1)


class _Accumulator:
    """Per-horizon sums for one method: pooled segmentation labels, per-image depth / flow errors."""

    def __init__(self) -> None:
        self.labels: list[torch.Tensor] = []
        self.depth: list[torch.Tensor] = []
        self.flow: list[torch.Tensor] = []

    def add(self, pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> None:
        self.labels.append(pred["segmentation"].to(torch.uint8))
        self.depth.append(_per_image(silog_per_image, pred["depth"], target["depth"], target["depth_valid"]))
        self.flow.append(_per_image(epe_per_image, pred["flow"], target["flow"], target["flow_valid"]))

    def per_horizon(self, seg_target: torch.Tensor, num_classes: int) -> dict[str, list[float]]:
        labels = torch.cat(self.labels)
        seg = [float(iou(labels[:, j].long(), seg_target[:, j].clamp_min(0), num_classes,
                         valid=seg_target[:, j] >= 0)[1]) for j in range(labels.shape[1])]
        return {"segmentation": seg, "depth": torch.cat(self.depth).nanmean(0).tolist(),
                "flow": torch.cat(self.flow).nanmean(0).tolist()}


def _targets(batch: TensorDictBase, t: int, n_f: int) -> dict[str, torch.Tensor]:
    fut = slice(t + 1, t + 1 + n_f)
    seg = batch.get(keys.SEGMENTATION)[:, fut]
    return {"segmentation": seg.clamp_min(0), "segmentation_valid": seg >= 0,
            "depth": batch.get(keys.DEPTH)[:, fut], "depth_valid": batch.get(keys.DEPTH_VALID)[:, fut].bool(),
            "flow": batch.get(keys.FLOW)[:, fut], "flow_valid": batch.get(keys.FLOW_VALID)[:, fut].bool()}


def _prediction(td: TensorDictBase) -> dict[str, torch.Tensor]:
    return {"segmentation": td.get(keys.PRED_SEGMENTATION).argmax(-3).cpu(), "depth": td.get(keys.PRED_DEPTH).cpu(),
            "flow": td.get(keys.PRED_FLOW).cpu()}


@torch.no_grad()
def evaluate(
    model: PFPModel,
    batches: Iterable[TensorDictBase],
    *,
    num_samples: int = 4,
    device: str | torch.device | None = None,
) -> dict:
    """Tables 1, 2 and 4 of the paper on ``batches`` (each ``[B]`` with ``[B, S, ...]`` entries).

    Args:
        model: any :class:`PFPModel` (probabilistic or not, any temporal model).
        batches: held-out sequences of at least ``T + N_f`` frames.
        num_samples: N latent samples per sequence (best-of-N, DDM), >= 2; drawn in one batched
            call on the batch repeated along a new leading dim.

    Returns:
        A JSON-able dict: ``perception[method]`` (per-horizon lists of ``segmentation``, ``depth``,
        ``flow``, ``m_perception`` (against Repeat frame), ``m_perception_vs_constant_motion`` and their
        ``mean`` over horizons; methods: ``repeat_frame``, ``constant_motion``, ``warp_true_flow`` (an
        oracle), ``sample``, ``mean_latent``, ``best_of_N``), ``diversity`` (DDM per task),
        ``control`` (balanced MAE per extrapolation step), ``present_entropy``, ``ego_forecast`` (per future
        frame: ``speed`` and ``steering`` MAE of the forecast, ``last_speed``, ``last_steering`` of the last
        applied controls held; None without the forecast).
    """
    # One pass feeds every table: each batch is sampled once and all methods score the same draws, so the
    # per-batch steps share their tensors and stay in one loop.
    if num_samples < 2:
        raise ValueError(f"num_samples must be >= 2 (best-of-N and DDM compare samples), got {num_samples}.")
    io = model.io
    data = io.data
    t, n_f, n_c, k = data.present_index, data.future_frames, data.control_horizon, data.num_classes
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model = model.to(device).eval()
    present = model.with_latent_source("present")
    best_name = f"best_of_{num_samples}"
    # Constant motion needs the flow of a past frame before the present one (T >= 2).
    baselines = {name: fn for name, fn in BASELINES.items() if name != "constant_motion" or t >= 1}
    methods = {name: _Accumulator() for name in (*baselines, "sample", "mean_latent", best_name)}
    ddm: list[torch.Tensor] = []
    seg_targets, entropies, controls, ego, familiarity = [], [], [], [], []
    gate = getattr(model.parts.get("ego_controls"), "familiarity", None)
    gate = gate if gate is not None and gate.fitted else None
    sequences = 0
    for batch in batches:
        batch = batch.to(device)
        _check_batch(batch, data)
        target = {key: (v.cpu() if v is not None else None) for key, v in _targets(batch, t, n_f).items()}
        seg_targets.append(torch.where(target["segmentation_valid"], target["segmentation"], -1))
        sequences += batch.shape[0]
        for name, baseline in baselines.items():
            methods[name].add(baseline(batch.cpu(), present_index=t, future_frames=n_f), target)

        sampled = present(batch.expand(num_samples, *batch.batch_size).clone(False))
        samples = _prediction(sampled)  # [N, B, N_f, ...]
        methods["sample"].add({key: v[0] for key, v in samples.items()}, target)
        with set_interaction_type(InteractionType.DETERMINISTIC):
            methods["mean_latent"].add(_prediction(present(batch.clone(False))), target)

        dist = torch.stack([_distances({key: v[s] for key, v in samples.items()}, target)
                            for s in range(num_samples)])  # [N, B, N_f, 3]
        best = dist.nanmean(2).argmin(0)  # [B, 3]: per sequence and task, the closest sample overall
        rows = torch.arange(batch.shape[0])
        methods[best_name].add({task: samples[task][best[:, i], rows] for i, task in enumerate(PERCEPTION_TASKS)}, target)
        ddm.append(_ddm(samples, target))

        if keys.PRESENT_SCALE in sampled.keys(include_nested=True):
            entropies.append(differential_entropy(sampled.get(keys.PRESENT_SCALE)[0]).cpu())
        controls.append(_controls(sampled, batch, present_index=t, control_horizon=n_c))
        if keys.EGO_SPEED in sampled.keys(include_nested=True):
            ego.append(_ego_forecast(sampled, batch, present_index=t, future_frames=n_f))
            if gate is not None:
                familiarity.append(gate(sampled.get(keys.DYNAMICS)[0][:, t]).cpu())
    if sequences == 0:
        raise ValueError("evaluate() got no batches; pass a non-empty iterable of held-out sequences.")

    seg_target = torch.cat(seg_targets)
    perception = {name: acc.per_horizon(seg_target, k) for name, acc in methods.items()}
    for suffix, reference in (("", "repeat_frame"), ("_vs_constant_motion", "constant_motion")):
        if reference in perception:
            _add_m_perception(perception, perception[reference], f"m_perception{suffix}")
    ddm_all = torch.cat(ddm)  # [sequences, N_f, 3]
    diversity = {task: ddm_all[..., i].nanmean(0).tolist() for i, task in enumerate(PERCEPTION_TASKS)}
    diversity["mean"] = {task: _nanmean(diversity[task]) for task in PERCEPTION_TASKS}
    pred, true, steer = (torch.cat(parts) for parts in zip(*controls))
    control = {
        name: [float(balanced_control_mae(pred[:, i, c], true[:, i, c], steer)) for i in range(n_c)]
        for c, name in enumerate(("speed", "steering"))
    }
    entropy = torch.cat(entropies) if entropies else None
    return {
        "config": io.name,
        "temporal_model": io.temporal_model,
        "probabilistic": io.probabilistic,
        "odometry_controls": model.config.decoder.odometry_controls if io.odometry else None,
        "sequences": sequences,
        "num_samples": num_samples,
        "horizons": list(range(1, n_f + 1)),
        "frame_rate": float(data.frame_rate),
        "methods": list(methods),
        "perception": perception,
        "diversity": diversity,
        "control": control,
        "present_entropy": None if entropy is None else {"mean": float(entropy.mean()), "std": float(entropy.std())},
        "ego_forecast": ({**_ego_forecast_mae(ego), "familiarity": _familiarity(familiarity)} if ego else None),
    }


def _familiarity(weights: list[torch.Tensor]) -> dict[str, float] | None:
    """The forecast's familiarity gate over the windows (:class:`~pfp_rl.models.familiarity.FamiliarityGate`): its
    mean weight and the shares of windows where it is fully open (1) and closed (0); None without a fitted gate."""
    if not weights:
        return None
    w = torch.cat(weights)
    return {"mean": float(w.mean()), "open": float((w == 1).float().mean()), "closed": float((w == 0).float().mean())}


def _ego_forecast(sampled: TensorDictBase, batch: TensorDictBase, *, present_index: int, future_frames: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The first sample's forecast (speed, steering) of frames t .. t + N_f - 1 [B, N_f, 2], the expert's [B, N_f, 2]
    and the last applied ones, frame t-1's [B, 1, 2], on the CPU."""
    forecast = torch.cat([sampled.get(keys.EGO_SPEED)[0], sampled.get(keys.EGO_STEERING)[0]], -1).cpu()
    controls = torch.cat([batch.get(keys.SPEED), batch.get(keys.STEERING)], -1).cpu()
    p = present_index
    return forecast, controls[:, p : p + future_frames], controls[:, p - 1 : p]


def _ego_forecast_mae(parts: list) -> dict[str, list[float]]:
    """Per future frame, the MAE of the forecast ego controls and of the last applied ones held (speed m/s,
    steering rad)."""
    forecast, true, last = (torch.cat(x) for x in zip(*parts))
    forecast_error, last_error = (forecast - true).abs().mean(0), (last - true).abs().mean(0)
    return {"speed": forecast_error[:, 0].tolist(), "steering": forecast_error[:, 1].tolist(),
            "last_speed": last_error[:, 0].tolist(), "last_steering": last_error[:, 1].tolist()}


def _controls(sampled: TensorDictBase, batch: TensorDictBase, *, present_index: int, control_horizon: int
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The first sample's extrapolated (speed, steering) [B, N_c, 2], the expert's [B, N_c, 2] and the expert's
    present steering [B] (the balancing bins), on the CPU."""
    out = {name: sampled.get((keys.CONTROL, name))[0].cpu() for name in ("speed", "acceleration", "steering",
                                                                          "steering_rate")}
    predicted = torch.cat([extrapolate_control(out["speed"], out["acceleration"], control_horizon),
                           extrapolate_control(out["steering"], out["steering_rate"], control_horizon)], -1)
    window = slice(present_index, present_index + control_horizon)
    expert = torch.cat([batch.get(keys.SPEED)[:, window], batch.get(keys.STEERING)[:, window]], -1).cpu()
    return predicted, expert, batch.get(keys.STEERING)[:, present_index, 0].cpu()


def evaluate_checkpoint(
    checkpoint: str | Path,
    data: str | Path | list,
    *,
    sequences: int = 64,
    batch_size: int = 8,
    num_samples: int = 4,
    device: str | torch.device | None = None,
    seed: int = 1234,
) -> dict:
    """Load a checkpoint, draw ``sequences`` fixed windows from the dataset folder(s) and :func:`evaluate`.

    ``seed`` picks the windows and the latent samples, so the same call gives the same report (torch's
    global RNG is left as it was).
    """
    from pfp_rl.data.sources import fixed_batches
    from pfp_rl.training.checkpoint import load_model

    cuda = [torch.device(device)] if device is not None and torch.device(device).type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):  # building the model draws its initial weights, too
        model = load_model(checkpoint, device=device)
        batches = fixed_batches(data if isinstance(data, list) else [data], model.config, sequences=sequences,
                                batch_size=batch_size, seed=seed)
        torch.manual_seed(seed)
        report = evaluate(model, batches, num_samples=num_samples, device=device)
    report["checkpoint"] = str(checkpoint)
    report["data"] = [str(d) for d in (data if isinstance(data, list) else [data])]
    return report


def _ddm(samples: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> torch.Tensor:
    """DDM per sequence, horizon and task: [B, N_f, 3]."""
    out = []
    for task in PERCEPTION_TASKS:
        b, n_f = target[task].shape[:2]
        ddm = diversity_distance(samples[task].flatten(1, 2), target[task].flatten(0, 1), PER_IMAGE_DISTANCES[task],
                                 valid=target[f"{task}_valid"].flatten(0, 1))
        out.append(ddm.view(b, n_f))
    return torch.stack(out, -1)


def _add_m_perception(perception: dict[str, dict], base: dict, key: str) -> None:
    """Every method's M_perception against ``base`` as ``key``, per horizon and in ``mean``."""
    n_f = len(base["segmentation"])
    for scores in perception.values():
        scores[key] = [_m_perception({task: scores[task][j] for task in PERCEPTION_TASKS},
                                     {task: base[task][j] for task in PERCEPTION_TASKS}) for j in range(n_f)]
        mean = scores.setdefault("mean", {task: _nanmean(scores[task]) for task in PERCEPTION_TASKS})
        mean[key] = _m_perception({task: mean[task] for task in PERCEPTION_TASKS}, {task: _nanmean(base[task]) for task in PERCEPTION_TASKS})


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else float("nan")


def _m_perception(model: dict[str, float], baseline: dict[str, float]) -> float:
    if any(math.isnan(v) for v in (*model.values(), *baseline.values())) or min(baseline.values()) <= 0:
        return float("nan")  # e.g. a perfect baseline (no motion at all): no relative change defined
    return m_perception(model, baseline)


def _check_batch(batch: TensorDictBase, data: DataConfig) -> None:
    s = batch.get(keys.PIXELS).shape[1] if batch.get(keys.PIXELS).ndim == 5 else 0
    if batch.batch_dims != 1 or s < data.sequence_length:
        raise ValueError(
            f"Evaluation batches must be [B] with entries [B, S >= {data.sequence_length}, ...] "
            f"(T + N_f of the checkpoint's config), got batch {tuple(batch.batch_size)} and pixels "
            f"{tuple(batch.get(keys.PIXELS).shape)}."
        )


_LABELS = {**BASELINE_LABELS, "sample": "Ours (sample)", "mean_latent": "Ours (mean latent)"}


INPUTS = {
    None: "The model reads images only.",
    "last": "Beside the images the model reads the ego's speed and steering applied over the last frame "
            "(t-1 -> t), known at t.",
    "next": "Beside the images the model reads the ego's speed and steering over the next frame (t -> t+1): "
            "its own decision at t, so these futures are conditioned on the ego's next control, which "
            "Repeat frame does not know.",
    "predicted": "Beside the images the model reads the ego's speed and steering applied up to t (known at t) and "
                 "forecasts those it will apply over the future frames, along which the view moves.",
}
"""What a report says of the inputs (``decoder.odometry_controls``, None without the odometry)."""


def _method_label(name: str) -> str:
    if name.startswith("best_of_"):
        return f"Ours (best of {name.removeprefix('best_of_')})"
    return _LABELS.get(name, name)


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _pct(value: float | None) -> str:
    text = _fmt(value, ".1f")
    return text if text == "–" else f"{text}%"


def format_markdown(report: dict, *, per_horizon: bool = True) -> str:
    """The report as Markdown: Tables 1, 2 and 4 (means over horizons, then one row per horizon)."""
    rate = report["frame_rate"]
    kind = "probabilistic" if report["probabilistic"] else "deterministic"
    lines = [
        f"# Evaluation: {report.get('checkpoint', report['config'])}",
        "",
        f"Config `{report['config']}`, temporal model `{report['temporal_model']}` ({kind}); "
        f"{report['sequences']} held-out sequences, {report['num_samples']} latent samples each, "
        f"horizons 1..{len(report['horizons'])} ({1 / rate:.1f} s .. {len(report['horizons']) / rate:.1f} s)."
        + (f" Present-distribution entropy {report['present_entropy']['mean']:.2f} ± "
           f"{report['present_entropy']['std']:.2f} nats." if report.get("present_entropy") else "")
        + f" {INPUTS[report.get('odometry_controls')]}",
        "",
        "## Table 1: future prediction (mean over the future frames)",
        "",
    ]
    perception, table1 = report["perception"], ["M_perception (↑)", "M_perception vs constant motion (↑)",
                                                 "Depth SILog (↓)", "Flow EPE px (↓)", "Seg. mIoU (↑)"]

    def table1_cells(p: dict, j: int | None) -> list[str]:  # j: a horizon, None: the mean over them
        m = p["mean"] if j is None else {k: v[j] if isinstance(v, list) else v for k, v in p.items() if k != "mean"}
        return [_pct(m["m_perception"]), _pct(m.get("m_perception_vs_constant_motion")), _fmt(m["depth"]),
                _fmt(m["flow"]), _fmt(m["segmentation"])]

    lines.append(markdown_table(["Method", *table1], [[_method_label(n), *table1_cells(perception[n], None)]
                                                      for n in report["methods"]]))
    div = report["diversity"]
    rows = [["mean", _fmt(div["mean"]["depth"]), _fmt(div["mean"]["flow"]), _fmt(div["mean"]["segmentation"])]]
    if per_horizon:
        rows += [[f"{h} ({h / rate:.1f} s)", _fmt(div["depth"][j]), _fmt(div["flow"][j]), _fmt(div["segmentation"][j])]
                 for j, h in enumerate(report["horizons"])]
    lines += ["", f"## Table 2: diversity distance metric (↓), {report['num_samples']} samples", "",
              markdown_table(["Horizon", "Depth", "Flow", "Seg."], rows)]
    control = report["control"]
    rows = [["present" if i == 0 else f"+{i} ({i / rate:.1f} s, extrapolated)", _fmt(steer), _fmt(speed)]
            for i, (steer, speed) in enumerate(zip(control["steering"], control["speed"]))]
    lines += ["", "## Table 4: control, MAE balanced by steering bins (↓)", "",
              markdown_table(["Step", "Steering (rad)", "Speed (m/s)"], rows)]
    ego = report.get("ego_forecast")
    if ego:
        rows = [[f"t+{i} ({i / rate:.1f} s)", _fmt(ego["steering"][i]), _fmt(ego["last_steering"][i]),
                 _fmt(ego["speed"][i]), _fmt(ego["last_speed"][i])] for i in range(len(ego["speed"]))]
        lines += ["", "## The ego's forecast controls, MAE (↓): the forecast against the last applied ones held", "",
                  markdown_table(["Frame", "Steering (rad)", "last (rad)", "Speed (m/s)", "last (m/s)"], rows)]
        gate = ego.get("familiarity")
        if gate:
            lines += ["", f"The familiarity gate lets the forecast apply with a mean weight of {gate['mean']:.2f}: in "
                          f"full on {gate['open']:.0%} of the windows, not at all (the last controls) on "
                          f"{gate['closed']:.0%} (before the speed limit's fade)."]
    if per_horizon:
        rows = [[f"{h} ({h / rate:.1f} s)", _method_label(n), *table1_cells(perception[n], j)]
                for j, h in enumerate(report["horizons"]) for n in report["methods"]]
        lines += ["", "## Table 1 per horizon", "", markdown_table(["Horizon", "Method", *table1], rows, "ll" + "r" * 5)]
    return "\n".join(lines) + "\n"


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``eval.json`` and ``eval.md`` to ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "eval.json", out_dir / "eval.md"
    json_path.write_text(json.dumps(report, indent=2, allow_nan=True))
    md_path.write_text(format_markdown(report))
    return md_path, json_path
