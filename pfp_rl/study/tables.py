"""The study's tables as rows beside the paper's numbers, and the claims checked on them.

Everything here is a pure function of :func:`pfp_rl.study.run.load_results`' dict
(``{"study": meta, "variants": {name: done.json}, "drive": {policy: results}}``): the tables are
built as lists of row dicts by :func:`build_tables` and written as JSON by :func:`results_json`;
:mod:`pfp_rl.study.report` renders them as Markdown. A missing variant gives a row of dashes, never
an error, so a partial study renders too.
"""
from __future__ import annotations

import math
from typing import Any

import torch

from pfp_rl.evaluation.baselines import BASELINE_LABELS
from pfp_rl.evaluation.metrics import PERCEPTION_TASKS
from pfp_rl.study.settings import AMBIGUOUS_SCENARIOS, STUDY_SCENARIOS
from pfp_rl.study.variants import (
    ABLATION_LABELS,
    COMPARED_MODELS,
    PAPER_ABLATIONS,
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLE4,
    study_variants,
)

__all__ = ["build_tables", "results_json", "format_number", "format_percent"]

DASH = "–"


def format_number(value: float | None, fmt: str = ".3f") -> str:
    """``value`` in ``fmt``, or a dash for a missing or NaN value."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return DASH
    return format(value, fmt)


def format_percent(value: float | None) -> str:
    """``value`` as a signed percentage, or a dash for a missing or NaN value."""
    return DASH if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:+.1f}%"


def _perception(record: dict | None, method: str = "sample") -> dict | None:
    if record is None:
        return None
    perception = record["eval"]["perception"]
    return perception.get(method) or perception.get("sample")


BASELINE_ROWS = ("repeat_frame", "constant_motion", "warp_true_flow")
"""The baselines of :mod:`pfp_rl.evaluation.baselines` shown above the models (the last one an oracle)."""


def _baseline(variants: dict[str, dict], name: str = "repeat_frame") -> dict | None:
    """A baseline's scores: the same for every variant (same test windows); None if no variant has it
    (a study evaluated before the baseline existed)."""
    for record in variants.values():
        return record["eval"]["perception"].get(name)
    return None


def _table1_names() -> list[tuple[str, str]]:
    rows = [("", "static")]
    for group, suffix in (("deterministic", "det"), ("probabilistic", "prob")):
        rows += [(group, f"{m}-{suffix}") for m in COMPARED_MODELS]
    return rows


def _label(name: str) -> str:
    if name in BASELINE_LABELS:
        return BASELINE_LABELS[name]
    return next((v.label for v in study_variants() if v.name == name), name)


def _perception_row(name: str, group: str, scores: dict | None, paper: tuple | None) -> dict[str, Any]:
    mean = scores["mean"] if scores else {}
    return {
        "variant": name, "group": group, "label": _label(name), "finished": scores is not None,
        "m_perception": mean.get("m_perception"),
        "m_perception_vs_constant_motion": mean.get("m_perception_vs_constant_motion"),
        "depth": mean.get("depth"), "flow": mean.get("flow"), "segmentation": mean.get("segmentation"),
        "per_step": {k: scores.get(k) for k in ("m_perception", "m_perception_vs_constant_motion", *PERCEPTION_TASKS)}
        if scores else None,
        "paper": dict(zip(("m_perception", "depth", "flow", "segmentation"), paper)) if paper else None,
    }


def _kendall_tau(a: list[float], b: list[float]) -> float | None:
    pairs = [(i, j) for i in range(len(a)) for j in range(i + 1, len(a))]
    if not pairs:
        return None
    sign = lambda x: (x > 0) - (x < 0)  # noqa: E731
    return sum(sign(a[i] - a[j]) * sign(b[i] - b[j]) for i, j in pairs) / len(pairs)


def _entropy_row(name: str, record: dict) -> dict[str, Any] | None:
    from pfp_rl.evaluation.metrics import auroc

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
    table1 = [_perception_row(n, "", _baseline(variants, n), PAPER_TABLE1.get(n)) for n in BASELINE_ROWS]
    table1 += [_perception_row(n, g, _perception(variants.get(n)), PAPER_TABLE1.get(n)) for g, n in _table1_names()]
    sampling, table2, table4 = _sampling_rows(variants), _table2_rows(variants), _table4_rows(variants)
    ablations, collapse = _ablation_rows(variants), _collapse_rows(variants)
    entropy = [row for name, record in variants.items() if (row := _entropy_row(name, record))]
    return {"table1": table1, "table1_sampling": sampling, "table2": table2, "table4": table4,
            "ablations": ablations, "entropy": entropy, "latent_collapse": collapse,
            "driving": _driving_rows(results.get("drive", {})),
            "claims": _claims(table1, table2, table4, ablations, entropy) + _collapse_checks(sampling, collapse)}


def _sampling_rows(variants: dict[str, Any]) -> list[dict[str, Any]]:
    """M_perception of each probabilistic model by how the latent is chosen."""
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
    return sampling


def _table2_rows(variants: dict[str, Any]) -> list[dict[str, Any]]:
    """Table 2: the DDM of each probabilistic model beside the paper's."""
    table2 = []
    for model in COMPARED_MODELS:
        name = f"{model}-prob"
        record = variants.get(name)
        mean = record["eval"]["diversity"]["mean"] if record else {}
        table2.append({"variant": name, "label": _label(name), **{t: mean.get(t) for t in PERCEPTION_TASKS},
                       "paper": dict(zip(("depth", "flow", "segmentation"), PAPER_TABLE2[name]))})
    return table2


def _table4_rows(variants: dict[str, Any]) -> list[dict[str, Any]]:
    """Table 4: open-loop control errors at the present frame (and per extrapolated step)."""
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
    return table4


def _ablation_rows(variants: dict[str, Any]) -> list[dict[str, Any]]:
    """Appendix A.3: IoU at the middle and last future step of each Temporal Block ablation."""
    ablations = []
    n_f = None
    for name in (*BASELINE_ROWS[:2], "ablation-i", "ablation-ii", "ablation-iii", "ablation-iv", "temporal_block-prob"):
        scores = _baseline(variants, name) if name in BASELINE_ROWS else _perception(variants.get(name))
        if scores:
            n_f = len(scores["segmentation"])
        steps = (max(1, (n_f or 10) // 2), n_f or 10)
        label = _label(name) if name in BASELINE_ROWS else ABLATION_LABELS[name.removeprefix("ablation-")
                                                                           if name.startswith("ablation") else "v"]
        ablations.append({"variant": name, "label": label, "steps": steps,
                          "iou_mid": scores["segmentation"][steps[0] - 1] if scores else None,
                          "iou_end": scores["segmentation"][steps[1] - 1] if scores else None,
                          "m_perception": scores["mean"]["m_perception"] if scores else None,
                          "paper": dict(zip(("iou_5", "iou_10"), PAPER_ABLATIONS.get(name, (None, None))))})
    return ablations


def _collapse_rows(variants: dict[str, Any]) -> list[dict[str, Any]]:
    """The latent-collapse diagnostics of each probabilistic variant."""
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
    return collapse


def _driving_rows(drive: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per policy and scenario of the closed-loop runs."""
    driving = []
    for policy in ("expert", "imitation", "plan"):
        entry = drive.get(policy)
        if not entry:
            continue
        for scenario, value in entry["scenarios"].items():
            driving.append({"policy": policy, "variant": entry.get("variant"), "scenario": scenario,
                            **value["summary"]})
    return driving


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
                   f"sample diversity {value:.4f}, present sigma {format_number(ours['present_sigma'])}"})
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
    # Long on purpose: one short block per claim of the paper, in the order of the report's table, each
    # reading only the rows it names; split up, the claims would no longer read as the list they are.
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
        best = {t: min(ddm, key=lambda r: r[t])["variant"] for t in PERCEPTION_TASKS}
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
    models = [r for r in ablations if r["variant"] not in BASELINE_ROWS]
    ab = [r for r in models if r["iou_end"] is not None]
    if len(ab) == len(models):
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
