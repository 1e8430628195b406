"""The study's report: its tables as rows (for JSON) and as Markdown beside the paper's numbers.

Everything here is a pure function of :func:`pfp_rl.study.load_results`' dict
(``{"study": meta, "variants": {name: done.json}, "drive": {policy: results}}``): the tables are
built as lists of row dicts by :func:`build_tables`, written as JSON by :func:`results_json` and as
Markdown by :func:`render_report`. A missing variant gives a row of dashes, never an error, so a
partial study renders too.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from pfp_rl.study import AMBIGUOUS_SCENARIOS, STUDY_SCENARIOS
from pfp_rl.study_variants import (
    ABLATION_LABELS,
    COMPARED_MODELS,
    PAPER_ABLATIONS,
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLE4,
    study_variants,
)

__all__ = ["build_tables", "results_json", "render_report"]

TASKS = ("segmentation", "depth", "flow")
DASH = "–"


def _num(value: float | None, fmt: str = ".3f") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return DASH
    return format(value, fmt)


def _pct(value: float | None) -> str:
    return DASH if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:+.1f}%"


def _perception(record: dict | None, method: str = "sample") -> dict | None:
    if record is None:
        return None
    perception = record["eval"]["perception"]
    return perception.get(method) or perception.get("sample")


def _repeat_frame(variants: dict[str, dict]) -> dict | None:
    """The Repeat-frame baseline: the same for every variant (same test windows)."""
    for record in variants.values():
        return record["eval"]["perception"]["repeat_frame"]
    return None


def _table1_names() -> list[tuple[str, str]]:
    rows = [("", "static")]
    for group, suffix in (("deterministic", "det"), ("probabilistic", "prob")):
        rows += [(group, f"{m}-{suffix}") for m in COMPARED_MODELS]
    return rows


def _label(name: str) -> str:
    if name == "repeat_frame":
        return "Repeat frame"
    return next((v.label for v in study_variants() if v.name == name), name)


def _perception_row(name: str, group: str, scores: dict | None, paper: tuple | None) -> dict[str, Any]:
    mean = scores["mean"] if scores else {}
    return {
        "variant": name, "group": group, "label": _label(name), "finished": scores is not None,
        "m_perception": mean.get("m_perception"), "depth": mean.get("depth"), "flow": mean.get("flow"),
        "segmentation": mean.get("segmentation"),
        "per_step": {k: scores[k] for k in ("m_perception", *TASKS)} if scores else None,
        "paper": dict(zip(("m_perception", "depth", "flow", "segmentation"), paper)) if paper else None,
    }


def _kendall_tau(a: list[float], b: list[float]) -> float | None:
    pairs = [(i, j) for i in range(len(a)) for j in range(i + 1, len(a))]
    if not pairs:
        return None
    sign = lambda x: (x > 0) - (x < 0)  # noqa: E731
    return sum(sign(a[i] - a[j]) * sign(b[i] - b[j]) for i, j in pairs) / len(pairs)


def _entropy_row(name: str, record: dict) -> dict[str, Any] | None:
    from pfp_rl.metrics import auroc

    records = record.get("entropy") or []
    if not records:
        return None
    by = {s: [r["entropy"] for r in records if r["scenario"] == s] for s in STUDY_SCENARIOS}
    straight = [r["entropy"] for r in records if r["scenario"] == "highway" and r["straight"]]

    def area(positive: list[float]) -> float | None:
        if not positive or not straight:
            return None
        scores = torch.tensor(positive + straight)
        labels = torch.tensor([1] * len(positive) + [0] * len(straight))
        return auroc(scores, labels)

    def mean(values: list[float]) -> float | None:
        return sum(values) / len(values) if values else None

    ambiguous = [e for s in AMBIGUOUS_SCENARIOS for e in by[s]]
    return {"variant": name, "label": _label(name), "windows": {s: len(v) for s, v in by.items()},
            "straight_highway_windows": len(straight),
            "mean_entropy": {**{s: mean(v) for s, v in by.items()}, "straight_highway": mean(straight)},
            "auroc": {"ambiguous_vs_straight_highway": area(ambiguous),
                      **{f"{s}_vs_straight_highway": area(by[s]) for s in AMBIGUOUS_SCENARIOS}}}


def build_tables(results: dict[str, Any]) -> dict[str, Any]:
    """Every table of the report as a list of row dicts (None where a variant has not finished)."""
    variants = results["variants"]
    base = _repeat_frame(variants)
    table1 = [_perception_row("repeat_frame", "", base, PAPER_TABLE1["repeat_frame"])]
    table1 += [_perception_row(n, g, _perception(variants.get(n)), PAPER_TABLE1.get(n)) for g, n in _table1_names()]

    sampling = []
    for model in COMPARED_MODELS:
        name = f"{model}-prob"
        record = variants.get(name)
        row = {"variant": name, "label": _label(name)}
        if record:
            n = record["eval"]["num_samples"]
            for method in ("sample", "mean_latent", f"best_of_{n}"):
                row[method.replace(f"_{n}", "_n")] = record["eval"]["perception"][method]["mean"]["m_perception"]
            row["num_samples"] = n
        sampling.append(row)

    table2 = []
    for model in COMPARED_MODELS:
        name = f"{model}-prob"
        record = variants.get(name)
        mean = record["eval"]["diversity"]["mean"] if record else {}
        table2.append({"variant": name, "label": _label(name), **{t: mean.get(t) for t in TASKS},
                       "paper": dict(zip(("depth", "flow", "segmentation"), PAPER_TABLE2[name]))})

    table4 = []
    for group, name in [("", "static"), ("", "control_only")] + _table1_names()[1:]:
        record = variants.get(name)
        control = record["eval"]["control"] if record else None
        m = None if name == "control_only" or not record else _perception(record)["mean"]["m_perception"]
        paper = PAPER_TABLE4[name]
        table4.append({"variant": name, "group": group, "label": _label(name), "m_perception": m,
                       "steering": control["steering"][0] if control else None,
                       "speed": control["speed"][0] if control else None,
                       "steering_per_step": control["steering"] if control else None,
                       "speed_per_step": control["speed"] if control else None,
                       "paper": dict(zip(("m_perception", "steering", "speed"), paper))})

    ablations = []
    n_f = None
    for name in ("repeat_frame", "ablation-i", "ablation-ii", "ablation-iii", "ablation-iv", "temporal_block-prob"):
        scores = base if name == "repeat_frame" else _perception(variants.get(name))
        if scores:
            n_f = len(scores["segmentation"])
        steps = (max(1, (n_f or 10) // 2), n_f or 10)
        label = "Repeat frame" if name == "repeat_frame" else ABLATION_LABELS[name.removeprefix("ablation-")
                                                                               if name.startswith("ablation") else "v"]
        ablations.append({"variant": name, "label": label, "steps": steps,
                          "iou_mid": scores["segmentation"][steps[0] - 1] if scores else None,
                          "iou_end": scores["segmentation"][steps[1] - 1] if scores else None,
                          "m_perception": scores["mean"]["m_perception"] if scores else None,
                          "paper": dict(zip(("iou_5", "iou_10"), PAPER_ABLATIONS[name]))})

    entropy = [row for name, record in variants.items() if (row := _entropy_row(name, record))]

    collapse = []
    for name, record in variants.items():
        if not record["config"]["distribution"]["probabilistic"]:
            continue
        held_out = record["train"].get("eval") or {}
        div = record["eval"]["diversity"]["mean"]
        collapse.append({"variant": name, "label": _label(name), "present_sigma": held_out.get("present_sigma"),
                         "present_entropy": held_out.get("present_entropy"),
                         "sample_diversity": held_out.get("sample_diversity"), "loss_kl": held_out.get("loss_kl"),
                         "train_present_sigma": (record["train"].get("losses") or {}).get("present_sigma"),
                         "train_future_sigma": (record["train"].get("losses") or {}).get("future_sigma"),
                         "ddm_segmentation": div.get("segmentation")})

    driving = []
    for policy in ("expert", "imitation", "plan"):
        entry = results.get("drive", {}).get(policy)
        if not entry:
            continue
        for scenario, value in entry["scenarios"].items():
            driving.append({"policy": policy, "variant": entry.get("variant"), "scenario": scenario,
                            **value["summary"]})

    return {"table1": table1, "table1_sampling": sampling, "table2": table2, "table4": table4,
            "ablations": ablations, "entropy": entropy, "latent_collapse": collapse, "driving": driving,
            "claims": _claims(table1, table2, table4, ablations, entropy) + _collapse_checks(sampling, collapse)}


COLLAPSE_DIVERSITY = 0.01
"""Below this fraction of differing future pixels between two samples, we call the latent collapsed."""


def _collapse_checks(sampling: list[dict], collapse: list[dict]) -> list[dict[str, Any]]:
    """Diagnostics behind the probabilistic claims: do samples differ, and does that help?"""
    checks = []
    ours = next((r for r in collapse if r["variant"] == "temporal_block-prob"), None)
    value = ours and ours["sample_diversity"]
    checks.append({"claim": f"(diagnostic) Samples of the present distribution give different futures (Temporal Block: "
                            f"> {COLLAPSE_DIVERSITY:.0%} of future pixels differ between two samples)",
                   "holds": None if value is None else value > COLLAPSE_DIVERSITY,
                   "evidence": DASH if value is None else
                   f"sample diversity {value:.4f}, present sigma {_num(ours['present_sigma'])}"})
    row = next((r for r in sampling if r["variant"] == "temporal_block-prob" and "sample" in r), None)
    if row and row.get("best_of_n") is not None and row.get("sample") is not None:
        gain = row["best_of_n"] - row["sample"]
        checks.append({"claim": "(diagnostic) Some sample covers the true future better than a single draw "
                                "(Temporal Block: best-of-N M_perception > one sample's)",
                       "holds": gain > 0, "evidence": f"{row['sample']:+.1f}% -> {row['best_of_n']:+.1f}% "
                                                      f"(best of {row['num_samples']})"})
    return checks


def _claims(table1, table2, table4, ablations, entropy) -> list[dict[str, Any]]:
    """The paper's qualitative claims, each checked on our numbers (None: not enough finished)."""
    rows = {r["variant"]: r for r in table1}
    m = {k: r["m_perception"] for k, r in rows.items() if r["m_perception"] is not None}
    claims = []

    def claim(text: str, holds: bool | None, evidence: str) -> None:
        claims.append({"claim": text, "holds": holds, "evidence": evidence})

    det = [f"{x}-det" for x in COMPARED_MODELS]
    prob = [f"{x}-prob" for x in COMPARED_MODELS]
    have = [n for n in det if n in m]
    claim("Every deterministic temporal model beats Repeat frame (M_perception > 0)",
          all(m[n] > 0 for n in have) if len(have) == len(det) else None,
          ", ".join(f"{n} {m[n]:+.1f}%" for n in have) or DASH)
    claim("Static is worse than Repeat frame", m["static"] < 0 if "static" in m else None,
          f"static {m['static']:+.1f}%" if "static" in m else DASH)
    for group, names in (("deterministic", det), ("probabilistic", prob)):
        have = [n for n in names if n in m]
        best = max(have, key=m.get) if have else None
        claim(f"The Temporal Block is the best {group} model (M_perception)",
              best == names[-1] if len(have) == len(names) else None,
              f"best: {best} {m[best]:+.1f}%" if best else DASH)
    pairs = [(d, p) for d, p in zip(det, prob) if d in m and p in m]
    better = [p for d, p in pairs if m[p] > m[d]]
    claim("Each temporal model improves when trained probabilistically",
          len(better) == len(pairs) if len(pairs) == len(det) else None,
          f"{len(better)} of {len(pairs)}: " + ", ".join(f"{p.split('-')[0]} {m[d]:+.1f}% -> {m[p]:+.1f}%"
                                                          for d, p in pairs) if pairs else DASH)
    both = [n for n in det + prob if n in m]
    tau = _kendall_tau([m[n] for n in both], [PAPER_TABLE1[n][0] for n in both]) if len(both) > 1 else None
    claim("Same ordering of the 8 temporal variants by M_perception as the paper (Kendall tau = 1)",
          tau == 1.0 if len(both) == len(det + prob) else None,
          f"tau = {tau:+.2f} over {len(both)} variants" if tau is not None else DASH)
    ddm = [r for r in table2 if r["segmentation"] is not None]
    if len(ddm) == len(table2):
        best = {t: min(ddm, key=lambda r: r[t])["variant"] for t in TASKS}
        claim("The Temporal Block has the lowest DDM on every task",
              all(v == "temporal_block-prob" for v in best.values()),
              ", ".join(f"{t}: {v}" for t, v in best.items()))
    else:
        claim("The Temporal Block has the lowest DDM on every task", None, DASH)
    ctrl = {r["variant"]: r for r in table4 if r["steering"] is not None}
    future = [n for n in det + prob if n in ctrl]
    if "control_only" in ctrl and future:
        ref = ctrl["control_only"]
        wins = [n for n in future if ctrl[n]["steering"] < ref["steering"] and ctrl[n]["speed"] < ref["speed"]]
        claim("Training with future prediction improves control over control-only (steering and speed)",
              len(wins) == len(future) if len(future) == len(det + prob) else None,
              f"{len(wins)} of {len(future)} variants beat control-only "
              f"(steering {ref['steering']:.4f}, speed {ref['speed']:.4f})")
    else:
        claim("Training with future prediction improves control over control-only (steering and speed)", None, DASH)
    if "control_only" in ctrl and "static" in ctrl:
        a, b = ctrl["control_only"], ctrl["static"]
        claim("Control-only (temporal) beats Static in control",
              a["steering"] < b["steering"] and a["speed"] < b["speed"],
              f"steering {a['steering']:.4f} vs {b['steering']:.4f}, speed {a['speed']:.4f} vs {b['speed']:.4f}")
    cpairs = [(d, p) for d, p in zip(det, prob) if d in ctrl and p in ctrl]
    if len(cpairs) == len(det):
        wins = [p for d, p in cpairs if ctrl[p]["steering"] + ctrl[p]["speed"] < ctrl[d]["steering"] + ctrl[d]["speed"]]
        claim("Probabilistic models control better than their deterministic counterparts (steering + speed)",
              len(wins) == len(cpairs), f"{len(wins)} of {len(cpairs)}")
    else:
        claim("Probabilistic models control better than their deterministic counterparts (steering + speed)",
              None, DASH)
    ab = [r for r in ablations[1:] if r["iou_end"] is not None]
    if len(ab) == len(ablations) - 1:
        best = max(ab, key=lambda r: r["iou_end"])
        claim("Ablation (v), the full Temporal Block, has the best IoU at the last step", best["variant"] ==
              "temporal_block-prob", f"best: {best['label']} {best['iou_end']:.3f}")
    else:
        claim("Ablation (v), the full Temporal Block, has the best IoU at the last step", None, DASH)
    ours = next((r for r in entropy if r["variant"] == "temporal_block-prob"), None)
    value = ours["auroc"]["ambiguous_vs_straight_highway"] if ours else None
    claim("The present distribution's entropy is higher at intersections / roundabouts than on a straight "
          "highway (AUROC > 0.5, Temporal Block)", None if value is None else value > 0.5,
          f"AUROC {value:.3f}" if value is not None else DASH)
    return claims


def results_json(results: dict[str, Any], *, partial: bool) -> dict[str, Any]:
    """The tables plus how they were made, for ``RESULTS.json``."""
    meta = results["study"]
    return {"status": "partial" if partial else "complete", "finished_variants": sorted(results["variants"]),
            "study": meta, "tables": build_tables(results),
            "timings": {n: r.get("seconds") for n, r in results["variants"].items()}}


# Markdown ---------------------------------------------------------------------------------------


def _md(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "l" + "r" * (len(header) - 1)
    marks = ["---:" if a == "r" else "---" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(marks) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _group(row: dict) -> str:
    return {"deterministic": "det.", "probabilistic": "prob."}.get(row.get("group", ""), "")


def _how(results: dict[str, Any], *, partial: bool) -> list[str]:
    meta = results["study"]
    settings = meta.get("settings", {})
    invocations = meta.get("invocations", [])
    lines = []
    total = len(meta.get("variants", [])) or len(study_variants())
    status = (f"**PARTIAL**: {len(results['variants'])} of {total} variants finished; rows of dashes are "
              "missing. Rerun the same command to resume." if partial else
              f"Complete: {len(results['variants'])} of {total} variants.")
    lines += [f"> Status: {status}", ""]
    if meta.get("quick"):
        lines += ["> **Smoke run (`--quick`)**: debug preset, a handful of frames and steps. These numbers say "
                  "nothing about the method; they only show that the pipeline runs end to end.", ""]
    lines += ["## How these numbers were made", ""]
    for inv in invocations[-3:]:
        lines.append(f"- Command: `{inv['command']}` (started {inv['started']}, ran "
                     f"{_num(inv.get('seconds'), '.0f')} s)")
    if len(invocations) > 3:
        lines.append(f"- ({len(invocations) - 3} earlier invocations of this study folder not shown)")
    if invocations:
        mach = invocations[-1]["machine"]
        jobs = settings.get("jobs", 1)
        threads = settings.get("threads") or (1 if jobs > 1 else mach["torch_threads"])
        lines.append(f"- Machine: {mach['cpu']}, {mach['logical_cpus']} logical CPUs"
                     f"{', GPU ' + mach['cuda'] if mach.get('cuda') else ', no GPU'}; {jobs} variant(s) trained at "
                     f"a time, {threads} torch thread(s) per process; torch {mach['torch']}; "
                     f"load average at start {', '.join(f'{x:.1f}' for x in mach.get('load_average') or [])}")
    if settings:
        lines.append(f"- Preset `{settings['preset']}`; {settings['steps']} training steps per variant, batch "
                     f"{settings.get('batch_size') or 'preset default'}; training seed {settings['seed']}; "
                     f"{settings['num_samples']} latent samples per test window")
    data = meta.get("data", {})
    for split in ("train", "test"):
        if split in data:
            parts = [f"{s} {d['episodes']} episodes / {d['frames']} frames (seeds {min(d['seeds'])}-{max(d['seeds'])})"
                     for s, d in data[split].items()]
            lines.append(f"- {split.capitalize()} set: " + "; ".join(parts))
    if meta.get("test_windows"):
        lines.append("- Test windows (T + N_f frames, uniform, fixed seed): "
                     + ", ".join(f"{s} {n}" for s, n in meta["test_windows"].items()))
    times = [r["seconds"]["train"] + r["seconds"]["eval"] for r in results["variants"].values()]
    if times:
        lines.append(f"- Wall time: data collection {_num(meta.get('data_seconds'), '.0f')} s; per variant "
                     f"{min(times):.0f}-{max(times):.0f} s (mean {sum(times) / len(times):.0f} s, training + "
                     f"evaluation); all variants {sum(times) / 60:.1f} min")
    return lines + [""]


def _table1_md(tables: dict) -> str:
    header = ["", "Temporal model", "M_perc. ↑", "paper", "Depth SILog ↓", "paper", "Flow EPE ↓", "paper",
              "Seg. IoU ↑", "paper"]
    rows = []
    for r in tables["table1"]:
        p = r["paper"] or {}
        rows.append([_group(r), r["label"], _pct(r["m_perception"]), _pct(p.get("m_perception")), _num(r["depth"]),
                     _num(p.get("depth")), _num(r["flow"]), _num(p.get("flow")), _num(r["segmentation"]),
                     _num(p.get("segmentation"))])
    return _md(header, rows, "ll" + "r" * 8)


def _per_step_md(tables: dict, metric: str) -> str:
    finished = [r for r in tables["table1"] if r["per_step"]]
    if not finished:
        return "(no finished variant)"
    n_f = len(finished[0]["per_step"][metric])
    fmt = _pct if metric == "m_perception" else _num
    rows = [[_group(r), r["label"], *(fmt(v) for v in r["per_step"][metric])] for r in finished]
    return _md(["", "Temporal model", *(f"i={i}" for i in range(1, n_f + 1))], rows, "ll" + "r" * n_f)


def _relative(path: str, base: str | None) -> str:
    import os

    return os.path.relpath(path, base) if base else path


def render_report(results: dict[str, Any], *, partial: bool, report_dir: str | None = None) -> str:
    """The whole ``RESULTS.md`` (figure links relative to ``report_dir``)."""
    tables = build_tables(results)
    meta = results["study"]
    out = ["# Results: the paper's tables on highway-env", "",
           "Hu et al., *Probabilistic Future Prediction for Video Scene Understanding* (ECCV 2020), reproduced "
           "with `pfp_rl` on highway-env scenes (bird's-eye view, intersection + roundabout + highway) instead of "
           "30 h of urban driving video. The paper's numbers stand beside ours for orientation only: a different "
           "world, a far smaller model and data set, and minutes of CPU training instead of 200k GPU steps. "
           "Compare orderings and signs, not values.", ""]
    out += _how(results, partial=partial)

    n_f = next((len(r["per_step"]["segmentation"]) for r in tables["table1"] if r["per_step"]), None)
    out += ["## Table 1: future prediction", "",
            f"Mean over the {n_f or 'N_f'} predicted future frames (i = 1..N_f). Segmentation: mean IoU pooled over "
            "the test set per step; depth: SILog per image; flow: EPE in pixels per image. M_perception: mean % "
            "improvement over Repeat frame. Probabilistic rows use one latent sample from the present distribution "
            "(the paper's inference); mean-latent and best-of-N are below.", "", _table1_md(tables), ""]
    for metric, title in (("m_perception", "M_perception"), ("segmentation", "Segmentation IoU ↑"),
                          ("depth", "Depth SILog ↓"), ("flow", "Flow EPE ↓")):
        out += [f"<details><summary>Table 1 per future step: {title}</summary>", "", _per_step_md(tables, metric),
                "", "</details>", ""]
    rows = [[r["label"], _pct(r.get("sample")), _pct(r.get("mean_latent")), _pct(r.get("best_of_n"))]
            for r in tables["table1_sampling"]]
    n = next((r["num_samples"] for r in tables["table1_sampling"] if "num_samples" in r), "N")
    out += ["Probabilistic models, M_perception by how the latent is chosen: one sample, the present mean, and the "
            f"best of {n} samples per window (an oracle: it shows whether some sample covers the true future).", "",
            _md(["Temporal model (prob.)", "sample", "mean latent", f"best of {n}"], rows), ""]

    rows = [[r["label"], _num(r["depth"]), _num(r["paper"]["depth"]), _num(r["flow"]), _num(r["paper"]["flow"]),
             _num(r["segmentation"]), _num(r["paper"]["segmentation"])] for r in tables["table2"]]
    out += ["## Table 2: diversity distance (DDM, ↓)", "",
            f"DDM = min_s d(Y, S_s) - E[d(S, S')] over {n} samples of the present distribution, per future frame, "
            "averaged; d = SILog, EPE, 1 - IoU. A collapsed present distribution (all samples equal) gives "
            "DDM = the single sample's error.", "",
            _md(["Temporal model (prob.)", "Depth", "paper", "Flow", "paper", "Seg.", "paper"], rows), ""]

    rows = [[_group(r), r["label"], _pct(r["m_perception"]), _pct(r["paper"]["m_perception"]),
             _num(r["steering"], ".4f"), _num(r["paper"]["steering"]), _num(r["speed"], ".4f"),
             _num(r["paper"]["speed"])] for r in tables["table4"]]
    out += ["## Table 4: driving policy (open loop)", "",
            "Mean absolute error of the control head at the present frame, balanced over 10 equal-width steering "
            "bins. Ours: steering in rad (front-wheel angle), speed in m/s; the paper does not state its units. "
            "The paper gives no M_perception for Static and Ours w/o future prediction (the latter predicts no "
            "future).",
            "", _md(["", "Temporal model", "M_perc.", "paper", "Steering ↓", "paper", "Speed ↓", "paper"], rows,
                    "ll" + "r" * 6), ""]

    steps = tables["ablations"][0]["steps"]
    rows = [[r["label"], _num(r["iou_mid"]), _num(r["paper"]["iou_5"]), _num(r["iou_end"]),
             _num(r["paper"]["iou_10"]), _pct(r["m_perception"])] for r in tables["ablations"]]
    out += ["## Appendix A.3: Temporal Block ablations", "",
            f"Probabilistic Temporal Blocks without some of the 3D convolutions or the global context. Future "
            f"segmentation IoU at i = {steps[0]} and i = {steps[1]} (at 5 Hz: {steps[0] / 5:.1f} s and "
            f"{steps[1] / 5:.1f} s; the paper's are on Cityscapes at 17 Hz: 0.29 s and 0.59 s).", "",
            _md(["Temporal Block variant", f"IoU i={steps[0]}", "paper i=5", f"IoU i={steps[1]}", "paper i=10",
                 "M_perc."], rows), ""]

    out += ["## Closed-loop driving", ""]
    if tables["driving"]:
        rows = [[r["policy"], r["variant"] or "-", r["scenario"], str(r["episodes"]), _num(r["collision_rate"], ".2f"),
                 _num(r["mean_speed"], ".1f"), _num(r["distance"], ".0f"), _num(r["on_road"], ".2f"),
                 _num(r["completion"], ".2f"), _num(r["decision_ms"], ".0f")] for r in tables["driving"]]
        out += ["The expert (IDM/MOBIL), the best imitation policy (lowest balanced control MAE in Table 4) and the "
                "CEM planner over the action-conditioned world model, on held-out seeds. The paper reports no "
                "closed-loop numbers.", "",
                _md(["policy", "model", "scenario", "episodes", "collision rate", "speed m/s", "distance m", "on road",
                     "completion", "ms/decision"], rows, "lll" + "r" * 7), ""]
    else:
        out += ["Not run yet (it runs once every variant has finished).", ""]

    out += ["## Does the present distribution's entropy flag ambiguous scenes?", "",
            "Paper, section 5.2: simple scenes have a low-entropy present distribution, intersections and roundabouts "
            "a high one. Differential entropy of the present distribution per test window; AUROC of entropy as a "
            "score separating intersection / roundabout windows (positives) from highway windows in which the expert "
            "keeps its lane throughout (negatives). 0.5 = no signal.", ""]
    if tables["entropy"]:
        rows = [[r["label"] + ("" if r["variant"].endswith("-prob") else f" ({r['variant']})"),
                 *(_num(r["mean_entropy"][s], ".2f") for s in (*STUDY_SCENARIOS, "straight_highway")),
                 _num(r["auroc"]["ambiguous_vs_straight_highway"]),
                 *(_num(r["auroc"][f"{s}_vs_straight_highway"]) for s in AMBIGUOUS_SCENARIOS)]
                for r in tables["entropy"]]
        out += [_md(["Model", "H intersection", "H roundabout", "H highway", "H straight highway", "AUROC all",
                     "AUROC intersection", "AUROC roundabout"], rows), ""]
    else:
        out += ["(no probabilistic variant finished)", ""]

    out += ["## Latent collapse diagnostics", "",
            "If the present distribution collapses (sigma -> 0, or the predictor ignores the latent), samples are "
            "identical, probabilistic = deterministic, and DDM = plain error. sigma: mean present-distribution "
            "standard deviation on held-out windows (and the last training batch's future sigma); sample "
            "diversity: fraction of future pixels whose class differs between two samples.", ""]
    if tables["latent_collapse"]:
        rows = [[r["label"] + f" ({r['variant']})", _num(r["present_sigma"], ".3f"),
                 _num(r["train_future_sigma"], ".3f"),
                 _num(r["present_entropy"], ".2f"), _num(r["sample_diversity"], ".4f"), _num(r["loss_kl"], ".4f"),
                 _num(r["ddm_segmentation"])] for r in tables["latent_collapse"]]
        out += [_md(["Model", "present sigma", "future sigma (train)", "present entropy", "sample diversity",
                     "KL loss (x lambda_p)", "DDM seg."], rows), ""]
    else:
        out += ["(no probabilistic variant finished)", ""]

    out += ["## The paper's claims, checked here", ""]
    verdict = {True: "yes", False: "**no**", None: "n/a (not finished)"}
    out += [_md(["Claim", "Holds here?", "Evidence"], [[c["claim"], verdict[c["holds"]], c["evidence"]]
                                                       for c in tables["claims"]], "lll"), ""]

    figures = meta.get("figures") or []
    if figures:
        out += ["## Sampled futures at an intersection", "",
                f"{figures[0]['variant']}: the intersection test windows where its {figures[0]['num_samples']} samples "
                "from the "
                "present distribution differ most (sample diversity = fraction of future pixels whose class differs "
                "between two samples). Rows: input, ground truth, then each sample's segmentation, depth and flow.", ""]
        out += [f"![sampled futures, sample diversity {f['sample_diversity']:.3f}]({_relative(f['path'], report_dir)})"
                for f in figures] + [""]
    if meta.get("shipped"):
        out += ["## Shipped checkpoints", ""] + [f"- {role}: {text}" for role, text in meta["shipped"].items()] + [""]
    notes = meta.get("notes") or []
    if notes:
        out += ["## Notes from this run", ""] + [f"- {n}" for n in notes] + [""]
    out += ["## How this differs from the paper", "",
            "- World and labels: highway-env scenes rendered as an ego-centred bird's-eye view with exact "
            "segmentation, free-space depth and flow labels (the paper: front camera, pseudo-labels from "
            "pre-trained networks).",
            "- Perception: a small CNN trained from scratch with the rest (the paper: a 25M-parameter encoder "
            "pre-trained on four data sets, plus PWC-Net).",
            "- Scale: the preset's model (see `pfp-rl params`), minutes of data and a few hundred training steps "
            "per variant on CPU; the paper trained 200k steps on 8 GPUs on 30 h of driving.",
            "- Table A.3 and the ablations: the paper's are on Cityscapes; ours on the same highway-env test set "
            "as Table 1.", ""]
    return "\n".join(out)
