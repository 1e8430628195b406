"""The study's variants (the rows of the paper's Tables 1, 2, 4 and A.3) and the paper's numbers.

Used by :mod:`pfp_rl.study.run` (what to train) and :mod:`pfp_rl.study.tables` (what to print beside ours).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pfp_rl.config.parts import TEMPORAL_BLOCK_ABLATIONS
from pfp_rl.config.pfp_config import PFPConfig

TEMPORAL_LABELS: dict[str, str] = {
    "res3d": "Res. 3D conv", "convgru": "ConvGRU", "s3d": "Sep. Inception", "temporal_block": "Temporal Block (ours)",
}
COMPARED_MODELS: tuple[str, ...] = ("res3d", "convgru", "s3d", "temporal_block")
# The paper's numbers (Hu et al. 2020), for the report to show ours beside them. ------------------
PAPER_TABLE1: dict[str, tuple[float, float, float, float]] = {
    # variant: (M_perception %, depth SILog, flow EPE, segmentation mean IoU); urban driving, 2 s ahead.
    "repeat_frame": (0.0, 1.467, 5.707, 0.356),
    "static": (-40.3, 1.980, 8.573, 0.229),
    "res3d-det": (6.9, 1.162, 5.437, 0.339),
    "convgru-det": (7.4, 1.097, 5.714, 0.346),
    "s3d-det": (9.6, 1.101, 5.300, 0.344),
    "temporal_block-det": (13.6, 1.090, 5.029, 0.367),
    "res3d-prob": (8.1, 1.107, 5.720, 0.356),
    "convgru-prob": (9.0, 1.101, 5.645, 0.359),
    "s3d-prob": (13.8, 1.040, 5.242, 0.371),
    "temporal_block-prob": (20.0, 0.970, 4.857, 0.396),
}
PAPER_TABLE2: dict[str, tuple[float, float, float]] = {
    # probabilistic variant: DDM (depth, flow, segmentation), lower is better.
    "res3d-prob": (0.823, 2.695, 0.474),
    "convgru-prob": (0.841, 2.683, 0.493),
    "s3d-prob": (0.799, 2.914, 0.469),
    "temporal_block-prob": (0.724, 2.676, 0.424),
}
PAPER_TABLE4: dict[str, tuple[float | None, float, float]] = {
    # variant: (M_perception %, steering MAE, speed MAE), balanced by steering bins.
    "static": (None, 0.049, 0.048),
    "control_only": (None, 0.043, 0.039),
    "res3d-det": (6.9, 0.039, 0.031),
    "convgru-det": (7.4, 0.041, 0.032),
    "s3d-det": (9.6, 0.040, 0.031),
    "temporal_block-det": (13.6, 0.036, 0.030),
    "res3d-prob": (8.1, 0.040, 0.028),
    "convgru-prob": (9.0, 0.038, 0.029),
    "s3d-prob": (13.8, 0.036, 0.029),
    "temporal_block-prob": (20.0, 0.033, 0.026),
}
PAPER_ABLATIONS: dict[str, tuple[float, float]] = {
    # Appendix A.3 on Cityscapes (17 Hz): future segmentation IoU at i = 5 and i = 10 frames.
    "repeat_frame": (0.393, 0.331),
    "ablation-i": (0.454, 0.411),
    "ablation-ii": (0.461, 0.411),
    "ablation-iii": (0.449, 0.413),
    "ablation-iv": (0.453, 0.413),
    "temporal_block-prob": (0.464, 0.416),
}

ABLATION_LABELS: dict[str, str] = {
    "i": "(i) (kt,ks,ks)",
    "ii": "(ii) (kt,ks,ks), (kt,1,ks)",
    "iii": "(iii) (kt,ks,ks), (kt,ks,1)",
    "iv": "(iv) (kt,ks,ks), (kt,1,ks), (kt,ks,1)",
    "v": "(v) Temporal Block (ours)",
}


@dataclass(frozen=True)
class Variant:
    """One trained model of the study: a name, a table label and overrides of the preset config.

    ``overrides`` are passed to :meth:`PFPConfig.replace`; loss weights live in ``config.loss``, so
    "control only" is ``{"loss": {"lambda_future_prediction": 0, "lambda_probabilistic": 0}}``.
    """

    name: str
    label: str
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    def config(self, base: PFPConfig) -> PFPConfig:
        return base.replace(**self.overrides)


def _name(model: str, probabilistic: bool) -> str:
    return f"{model}-{'prob' if probabilistic else 'det'}"


def study_variants() -> list[Variant]:
    """Every variant, most important first (a study cut short by its budget keeps these).

    ``static`` is deterministic (the paper lists one Static row); ``control_only`` is the Temporal
    Block trained with the control loss alone ("ours w/o future prediction", Table 4); the
    ablations (i)-(iv) are probabilistic Temporal Blocks ((v) is ``temporal_block-prob``); ``planner``
    is ``temporal_block-prob`` with action conditioning, which the planner needs (a separate model:
    its future predictor sees the future actions, which would flatter it in Table 1).
    """
    det = {"distribution": {"probabilistic": False}}
    prob = {"distribution": {"probabilistic": True}}
    variants = [
        Variant(_name("temporal_block", True), TEMPORAL_LABELS["temporal_block"],
                {"dynamics": {"model": "temporal_block"}, **prob}),
        Variant("static", "Static", {"dynamics": {"model": "static"}, **det}),
        Variant(_name("temporal_block", False), TEMPORAL_LABELS["temporal_block"],
                {"dynamics": {"model": "temporal_block"}, **det}),
        Variant("control_only", "Ours w/o future pred.",
                {"dynamics": {"model": "temporal_block"}, **det,
                 "loss": {"lambda_future_prediction": 0.0, "lambda_probabilistic": 0.0}}),
    ]
    for probabilistic in (True, False):
        for model in COMPARED_MODELS[:-1]:
            variants.append(Variant(_name(model, probabilistic), TEMPORAL_LABELS[model],
                                    {"dynamics": {"model": model}, **(prob if probabilistic else det)}))
    for ablation in TEMPORAL_BLOCK_ABLATIONS:
        if ablation != "v":
            variants.append(Variant(f"ablation-{ablation}", ABLATION_LABELS[ablation],
                                    {"dynamics": {"model": "temporal_block", "ablation": ablation}, **prob}))
    variants.append(Variant("planner", "Temporal Block, action-conditioned",
                            {"dynamics": {"model": "temporal_block"}, **prob, "future": {"action_conditioning": True}}))
    return variants
