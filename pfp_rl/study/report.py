"""The study's report as Markdown: every table of :mod:`pfp_rl.study.tables` beside the paper's numbers.

:func:`render_report` is a pure function of :func:`pfp_rl.study.run.load_results`' dict; a partial study
renders too, with dashes for the variants not run yet.
"""
from __future__ import annotations

from typing import Any

from pfp_rl.evaluation.markdown import markdown_table
from pfp_rl.study.settings import AMBIGUOUS_SCENARIOS, STUDY_SCENARIOS
from pfp_rl.study.tables import build_tables, format_number, format_percent
from pfp_rl.study.variants import study_variants

__all__ = ["render_report"]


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
                     f"{format_number(inv.get('seconds'), '.0f')} s)")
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
        lines.append(f"- Wall time: data collection {format_number(meta.get('data_seconds'), '.0f')} s; per variant "
                     f"{min(times):.0f}-{max(times):.0f} s (mean {sum(times) / len(times):.0f} s, training + "
                     f"evaluation); all variants {sum(times) / 60:.1f} min")
    return lines + [""]


def _table1_markdown(tables: dict) -> str:
    header = ["", "Temporal model", "M_perc. ↑", "paper", "M_perc. vs const. motion ↑", "Depth SILog ↓", "paper",
              "Flow EPE ↓", "paper", "Seg. IoU ↑", "paper"]
    rows = []
    for r in tables["table1"]:
        p = r["paper"] or {}
        rows.append([_group(r), r["label"], format_percent(r["m_perception"]), format_percent(p.get("m_perception")),
                     format_percent(r.get("m_perception_vs_constant_motion")), format_number(r["depth"]),
                     format_number(p.get("depth")), format_number(r["flow"]), format_number(p.get("flow")),
                     format_number(r["segmentation"]), format_number(p.get("segmentation"))])
    return markdown_table(header, rows, "ll" + "r" * 9)


def _per_step_markdown(tables: dict, metric: str) -> str:
    finished = [r for r in tables["table1"] if r["per_step"]]
    if not finished:
        return "(no finished variant)"
    n_f = len(finished[0]["per_step"]["segmentation"])
    fmt = format_percent if metric.startswith("m_perception") else format_number
    # a study evaluated before a metric existed has None there: a row of dashes
    rows = [[_group(r), r["label"], *(fmt(v) for v in (r["per_step"].get(metric) or [None] * n_f))] for r in finished]
    return markdown_table(["", "Temporal model", *(f"i={i}" for i in range(1, n_f + 1))], rows, "ll" + "r" * n_f)


def _relative(path: str, base: str | None) -> str:
    import os

    return os.path.relpath(path, base) if base else path


def _num_samples(tables: dict) -> int | str:
    """Latent samples per test window, as the sampling table recorded it ("N" before any variant finished)."""
    return next((r["num_samples"] for r in tables["table1_sampling"] if "num_samples" in r), "N")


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

    out += _table1_section(tables)
    out += _table2_section(tables)
    out += _table4_section(tables)
    out += _ablations_section(tables)
    out += _driving_section(tables)
    out += _entropy_section(tables)
    out += _collapse_section(tables)
    out += _claims_section(tables)
    out += _closing_section(tables, meta, report_dir)
    return "\n".join(out)


def _table1_section(tables: dict) -> list[str]:
    """Table 1 (future prediction), its per-step tables and the latent-sampling table."""
    out: list[str] = []
    n_f = next((len(r["per_step"]["segmentation"]) for r in tables["table1"] if r["per_step"]), None)
    out += ["## Table 1: future prediction", "",
            f"Mean over the {n_f or 'N_f'} predicted future frames (i = 1..N_f). Segmentation: mean IoU pooled over "
            "the test set per step; depth: SILog per image; flow: EPE in pixels per image. M_perception: mean % "
            "improvement over Repeat frame (the paper's baseline, our headline). Constant motion warps the present "
            "frame's labels along the last observed flow (t-1 -> t) at every step, with no learning "
            "(`pfp_rl.evaluation.baselines`, docs/BASELINES.md); the ego-centred scene scrolls, so it is a far stronger "
            "baseline, and every row's M_perception against it is shown too. The true-flow warp uses the future "
            "flow labels: an oracle bounding any model that warps the present, not a competitor. Probabilistic rows use one latent sample from the present distribution "
            "(the paper's inference); mean-latent and best-of-N are below.", "", _table1_markdown(tables), ""]
    for metric, title in (("m_perception", "M_perception"),
                          ("m_perception_vs_constant_motion", "M_perception vs constant motion"),
                          ("segmentation", "Segmentation IoU ↑"),
                          ("depth", "Depth SILog ↓"), ("flow", "Flow EPE ↓")):
        out += [f"<details><summary>Table 1 per future step: {title}</summary>", "", _per_step_markdown(tables, metric),
                "", "</details>", ""]
    rows = [[r["label"], format_percent(r.get("sample")), format_percent(r.get("mean_latent")), format_percent(r.get("best_of_n"))]
            for r in tables["table1_sampling"]]
    n = _num_samples(tables)
    out += ["Probabilistic models, M_perception by how the latent is chosen: one sample, the present mean, and the "
            f"best of {n} samples per window (an oracle: it shows whether some sample covers the true future).", "",
            markdown_table(["Temporal model (prob.)", "sample", "mean latent", f"best of {n}"], rows), ""]
    return out


def _table2_section(tables: dict) -> list[str]:
    """Table 2: diversity distance."""
    out: list[str] = []
    n = _num_samples(tables)
    rows = [[r["label"], format_number(r["depth"]), format_number(r["paper"]["depth"]), format_number(r["flow"]), format_number(r["paper"]["flow"]),
             format_number(r["segmentation"]), format_number(r["paper"]["segmentation"])] for r in tables["table2"]]
    out += ["## Table 2: diversity distance (DDM, ↓)", "",
            f"DDM = min_s d(Y, S_s) - E[d(S, S')] over {n} samples of the present distribution, per future frame, "
            "averaged; d = SILog, EPE, 1 - IoU. A collapsed present distribution (all samples equal) gives "
            "DDM = the single sample's error.", "",
            markdown_table(["Temporal model (prob.)", "Depth", "paper", "Flow", "paper", "Seg.", "paper"], rows), ""]
    return out


def _table4_section(tables: dict) -> list[str]:
    """Table 4: the driving policy, open loop."""
    out: list[str] = []
    rows = [[_group(r), r["label"], format_percent(r["m_perception"]), format_percent(r["paper"]["m_perception"]),
             format_number(r["steering"], ".4f"), format_number(r["paper"]["steering"]), format_number(r["speed"], ".4f"),
             format_number(r["paper"]["speed"])] for r in tables["table4"]]
    out += ["## Table 4: driving policy (open loop)", "",
            "Mean absolute error of the control head at the present frame, balanced over 10 equal-width steering "
            "bins. Ours: steering in rad (front-wheel angle), speed in m/s; the paper does not state its units. "
            "The paper gives no M_perception for Static and Ours w/o future prediction (the latter predicts no "
            "future).",
            "", markdown_table(["", "Temporal model", "M_perc.", "paper", "Steering ↓", "paper", "Speed ↓", "paper"], rows,
                    "ll" + "r" * 6), ""]
    return out


def _ablations_section(tables: dict) -> list[str]:
    """Appendix A.3: the Temporal Block ablations."""
    out: list[str] = []
    steps = tables["ablations"][0]["steps"]
    rows = [[r["label"], format_number(r["iou_mid"]), format_number(r["paper"]["iou_5"]), format_number(r["iou_end"]),
             format_number(r["paper"]["iou_10"]), format_percent(r["m_perception"])] for r in tables["ablations"]]
    out += ["## Appendix A.3: Temporal Block ablations", "",
            f"Probabilistic Temporal Blocks without some of the 3D convolutions or the global context. Future "
            f"segmentation IoU at i = {steps[0]} and i = {steps[1]} (at 5 Hz: {steps[0] / 5:.1f} s and "
            f"{steps[1] / 5:.1f} s; the paper's are on Cityscapes at 17 Hz: 0.29 s and 0.59 s).", "",
            markdown_table(["Temporal Block variant", f"IoU i={steps[0]}", "paper i=5", f"IoU i={steps[1]}", "paper i=10",
                 "M_perc."], rows), ""]
    return out


def _driving_section(tables: dict) -> list[str]:
    """Closed-loop driving: expert, imitation, planner."""
    out: list[str] = []
    out += ["## Closed-loop driving", ""]
    if tables["driving"]:
        rows = [[r["policy"], r["variant"] or "-", r["scenario"], str(r["episodes"]), format_number(r["collision_rate"], ".2f"),
                 format_number(r["mean_speed"], ".1f"), format_number(r["distance"], ".0f"), format_number(r["on_road"], ".2f"),
                 format_number(r["completion"], ".2f"), format_number(r["decision_ms"], ".0f")] for r in tables["driving"]]
        out += ["The expert (IDM/MOBIL), the best imitation policy (lowest balanced control MAE in Table 4) and the "
                "CEM planner over the action-conditioned world model, on held-out seeds. The paper reports no "
                "closed-loop numbers.", "",
                markdown_table(["policy", "model", "scenario", "episodes", "collision rate", "speed m/s", "distance m", "on road",
                     "completion", "ms/decision"], rows, "lll" + "r" * 7), ""]
    else:
        out += ["Not run yet (it runs once every variant has finished).", ""]
    return out


def _entropy_section(tables: dict) -> list[str]:
    """Section 5.2's claim: the present entropy flags ambiguous scenes."""
    out: list[str] = []
    out += ["## Does the present distribution's entropy flag ambiguous scenes?", "",
            "Paper, section 5.2: simple scenes have a low-entropy present distribution, intersections and roundabouts "
            "a high one. Differential entropy of the present distribution per test window; AUROC of entropy as a "
            "score separating intersection / roundabout windows (positives) from highway windows in which the expert "
            "keeps its lane throughout (negatives). 0.5 = no signal.", ""]
    if tables["entropy"]:
        rows = [[r["label"] + ("" if r["variant"].endswith("-prob") else f" ({r['variant']})"),
                 *(format_number(r["mean_entropy"][s], ".2f") for s in (*STUDY_SCENARIOS, "straight_highway")),
                 format_number(r["auroc"]["ambiguous_vs_straight_highway"]),
                 *(format_number(r["auroc"][f"{s}_vs_straight_highway"]) for s in AMBIGUOUS_SCENARIOS)]
                for r in tables["entropy"]]
        out += [markdown_table(["Model", "H intersection", "H roundabout", "H highway", "H straight highway", "AUROC all",
                     "AUROC intersection", "AUROC roundabout"], rows), ""]
    else:
        out += ["(no probabilistic variant finished)", ""]
    return out


def _collapse_section(tables: dict) -> list[str]:
    """Latent-collapse diagnostics."""
    out: list[str] = []
    out += ["## Latent collapse diagnostics", "",
            "If the present distribution collapses (sigma -> 0, or the predictor ignores the latent), samples are "
            "identical, probabilistic = deterministic, and DDM = plain error. sigma: mean present-distribution "
            "standard deviation on held-out windows (and the last training batch's future sigma); sample "
            "diversity: fraction of future pixels whose class differs between two samples.", ""]
    if tables["latent_collapse"]:
        rows = [[r["label"] + f" ({r['variant']})", format_number(r["present_sigma"], ".3f"),
                 format_number(r["train_future_sigma"], ".3f"),
                 format_number(r["present_entropy"], ".2f"), format_number(r["sample_diversity"], ".4f"), format_number(r["loss_kl"], ".4f"),
                 format_number(r["ddm_segmentation"])] for r in tables["latent_collapse"]]
        out += [markdown_table(["Model", "present sigma", "future sigma (train)", "present entropy", "sample diversity",
                     "KL loss (x lambda_p)", "DDM seg."], rows), ""]
    else:
        out += ["(no probabilistic variant finished)", ""]
    return out


def _claims_section(tables: dict) -> list[str]:
    """The paper's claims, each with whether it holds here."""
    out: list[str] = []
    out += ["## The paper's claims, checked here", ""]
    verdict = {True: "yes", False: "**no**", None: "n/a (not finished)"}
    out += [markdown_table(["Claim", "Holds here?", "Evidence"], [[c["claim"], verdict[c["holds"]], c["evidence"]]
                                                       for c in tables["claims"]], "lll"), ""]
    return out


def _closing_section(tables: dict, meta: dict, report_dir: str | None) -> list[str]:
    """Figures, shipped checkpoints, this run's notes, and how the study differs from the paper."""
    out: list[str] = []
    figures = meta.get("figures") or []
    if figures:
        out += ["## Sampled futures at an intersection", "",
                f"{figures[0]['variant']}: the intersection test windows where its {figures[0]['num_samples']} samples "
                "from the "
                "present distribution differ most (sample diversity = fraction of future pixels whose class differs "
                "between two samples). Rows: input, ground truth, the constant-motion baseline's segmentation, then each "
                "sample's segmentation, depth and flow.", ""]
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
    return out
