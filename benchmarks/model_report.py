"""The shipped model's report on held-out data: per scenario, per horizon and per class, against the baselines.

For each dataset folder (one scenario each, seeds no training used) it writes, into one Markdown file:

- Table 1 per horizon (:func:`pfp_rl.evaluation.evaluate.evaluate`): Repeat frame, constant motion, one sample,
  best of N; M_perception against Repeat frame and against constant motion;
- per-class IoU at +0.4 / +1.0 / +2.0 s of one sample beside Repeat frame's;
- how different the sampled futures are (:func:`pfp_rl.training.loop.sample_diversity`: the fraction of
  pixels whose class differs between two samples) and the present distribution's entropy;
- the entropy's AUROC, ambiguous scenes (intersection, roundabout) against straight highway driving
  (the paper's section 5.2 claim).

    python benchmarks/model_report.py --data data/final_intersection data/final_roundabout data/final_highway \
        --out docs/MODEL.md
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pfp_rl import keys  # noqa: E402
from pfp_rl.data.dataset import MANIFEST  # noqa: E402
from pfp_rl.data.sources import fixed_batches  # noqa: E402
from pfp_rl.envs.bev import CLASSES  # noqa: E402
from pfp_rl.evaluation.markdown import markdown_table  # noqa: E402
from pfp_rl.evaluation.baselines import repeat_frame  # noqa: E402
from pfp_rl.evaluation.evaluate import evaluate  # noqa: E402
from pfp_rl.evaluation.metrics import auroc, iou  # noqa: E402
from pfp_rl.study.run import default_checkpoint, entropy_records  # noqa: E402
from pfp_rl.study.settings import AMBIGUOUS_SCENARIOS  # noqa: E402
from pfp_rl.training.checkpoint import load_model  # noqa: E402
from pfp_rl.training.loop import sample_diversity  # noqa: E402

ROWS = {"repeat_frame": "Repeat frame", "constant_motion": "Constant motion", "sample": "Ours (sample)"}


def horizons_of(future_frames: int) -> tuple[int, ...]:
    """The horizons shown: the first two frames, the middle and the last (1, 2, 5, 10 for N_f = 10)."""
    return tuple(sorted({h for h in (1, 2, future_frames // 2, future_frames) if 1 <= h <= future_frames}))


@torch.no_grad()
def per_class_iou(model, batches, horizons: tuple[int, ...]) -> dict[str, dict[int, list[float]]]:
    """Per-class IoU of one present-distribution sample and of Repeat frame at the given horizons."""
    t, n_f, k = model.io.data.present_index, model.io.data.future_frames, model.io.data.num_classes
    present = model.with_latent_source("present").eval()
    preds, reps, targets = [], [], []
    for batch in batches:
        preds.append(present(batch.clone(False)).get(keys.PRED_SEGMENTATION).argmax(-3))
        reps.append(repeat_frame(batch, present_index=t, future_frames=n_f)["segmentation"])
        targets.append(batch.get(keys.SEGMENTATION)[:, t + 1 : t + 1 + n_f])
    pred, rep, target = torch.cat(preds), torch.cat(reps), torch.cat(targets)
    out: dict[str, dict[int, list[float]]] = {"sample": {}, "repeat_frame": {}}
    for h in horizons:
        valid = target[:, h - 1] >= 0
        for name, labels in (("sample", pred), ("repeat_frame", rep)):
            out[name][h] = iou(labels[:, h - 1], target[:, h - 1].clamp_min(0), k, valid=valid)[0].tolist()
    return out


def _f(value: float, spec: str = ".3f") -> str:
    return "–" if value != value else format(value, spec)  # NaN -> dash


def scenario_section(name: str, report: dict, classes: dict, diversity: dict, horizons: tuple[int, ...]) -> list[str]:
    p, rate = report["perception"], report["frame_rate"]
    best = next(m for m in report["methods"] if m.startswith("best_of_"))
    rows = {**ROWS, best: f"Ours (best of {report['num_samples']})"}
    header = ["method", "M_perception vs Repeat", "vs constant motion",
              *(f"seg / depth / flow +{h / rate:.1f} s" for h in horizons)]
    table = []
    for method, label in rows.items():
        s = p[method]
        table.append([label, f"{_f(s['mean']['m_perception'], '+.1f')}%",
                      f"{_f(s['mean'].get('m_perception_vs_constant_motion', float('nan')), '+.1f')}%",
                      *(f"{_f(s['segmentation'][h - 1])} / {_f(s['depth'][h - 1])} / {_f(s['flow'][h - 1], '.2f')}"
                        for h in horizons)])
    per_class = []
    for c, cls in enumerate(CLASSES):
        cells = [f"{_f(classes['sample'][h][c])} / {_f(classes['repeat_frame'][h][c])}" for h in horizons]
        if not all(cell == "– / –" for cell in cells):
            per_class.append([cls, *cells])
    lines = [f"### {name} ({report['sequences']} windows)", "",
             markdown_table(header, table, "lrr" + "l" * len(horizons)),
             "", "Per-class IoU, one sample / Repeat frame:", "",
             markdown_table(["class", *(f"+{h / rate:.1f} s" for h in horizons)], per_class)]
    lines += ["", f"Samples differ on {diversity['sample_diversity']:.3f} of the future pixels (pairs of 4 samples); "
              f"present entropy {diversity.get('present_entropy', float('nan')):.2f} nats; DDM "
              f"(seg / depth / flow) {report['diversity']['mean']['segmentation']:.3f} / "
              f"{report['diversity']['mean']['depth']:.3f} / {report['diversity']['mean']['flow']:.3f}.", ""]
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=str(default_checkpoint("model")))
    parser.add_argument("--data", nargs="+", required=True, help="one held-out dataset folder per scenario")
    parser.add_argument("--sequences", type=int, default=64)
    parser.add_argument("--out", default="docs/MODEL.md")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1234, help="the latent draws of each set (as pfp-rl eval's --seed)")
    args = parser.parse_args()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # before the minutes of evaluation, not after
    torch.set_num_threads(args.threads)
    model = load_model(args.checkpoint)
    horizons = horizons_of(model.io.data.future_frames)
    lines = [f"# The shipped model on held-out data: `{args.checkpoint}`", "",
             f"Written by `python benchmarks/model_report.py --data {' '.join(args.data)} --sequences "
             f"{args.sequences} --out {args.out}`. Cells: segmentation mIoU (↑) / depth SILog (↓) / flow EPE px (↓).", ""]
    summary, windows = {}, {}
    for folder in args.data:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
        scenario = manifest.get("scenario", Path(folder).name)
        # unseen scales too: what a camera the model never saw costs is part of the report
        batches = fixed_batches([folder], model.config, sequences=args.sequences, batch_size=16, check_scale=False)
        windows[scenario] = batches
        torch.manual_seed(args.seed)  # the same draws whatever building the model drew before
        report = evaluate(model, batches, num_samples=4)
        diversity = {k: sum(sample_diversity(model, b)[k] * b.shape[0] for b in batches) / report["sequences"]
                     for k in ("sample_diversity", "present_entropy")}
        lines += scenario_section(f"{scenario} at {manifest['metres_per_pixel']} m/px (`{folder}`)", report,
                                  per_class_iou(model, batches, horizons), diversity, horizons)
        summary[scenario] = {"report": report, "diversity": diversity}
    records = entropy_records(model, windows)
    straight = [r["entropy"] for r in records if r["scenario"] == "highway" and r["straight"]]
    for scenario in AMBIGUOUS_SCENARIOS:
        positive = [r["entropy"] for r in records if r["scenario"] == scenario]
        if positive and straight:
            area = auroc(torch.tensor(positive + straight), torch.tensor([1] * len(positive) + [0] * len(straight)))
            lines.append(f"Present entropy, {scenario} vs straight highway windows: AUROC {area:.3f} "
                         f"({len(positive)} vs {len(straight)} windows).")
            summary.setdefault("entropy_auroc", {})[scenario] = area
    Path(args.out).write_text("\n".join(lines) + "\n")
    Path(args.out).with_suffix(".json").write_text(json.dumps(summary, indent=1, default=float))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
