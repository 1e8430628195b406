"""Draws docs/figures/bev_classes.png, the README's picture of the labels: one frame per scenario.

Rows: roundabout, intersection, highway, merge (the expert after a few seconds of driving). Columns:
the model's input pixels, the segmentation in pfp_rl.evaluation.palette's colours, the depth on visualize's
scale (near = bright; not visible in the invalid colour); the legend and the colour bar below.

    python docs/figures/make_bev_classes.py
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pfp_rl import keys  # noqa: E402
from pfp_rl.envs.highway import make_highway_env  # noqa: E402
from pfp_rl.evaluation.palette import colour_classes, legend_handles  # noqa: E402
from pfp_rl.evaluation.pictures import colour_depth, depth_colour_bar  # noqa: E402

SCENARIOS = ("roundabout", "intersection", "highway", "merge")
MAX_DEPTH = 60.0
OUT = Path(__file__).with_name("bev_classes.png")


def main() -> None:
    fig, axes = plt.subplots(len(SCENARIOS), 3, figsize=(5.2, 7.4), dpi=100, layout="constrained")
    for row, scenario in zip(axes, SCENARIOS):
        env = make_highway_env(scenario, image_size=(128, 128), expert=True, seed=1)
        frame = env.rollout(15, break_when_any_done=False)[-1]  # 3 s in: other vehicles around
        row[0].imshow(frame[keys.PIXELS].permute(1, 2, 0).numpy())
        row[1].imshow(colour_classes(frame[keys.SEGMENTATION]), interpolation="nearest")
        row[2].imshow(colour_depth(frame[keys.DEPTH], frame[keys.DEPTH_VALID], max_depth=MAX_DEPTH),
                      interpolation="nearest")
        row[0].set_ylabel(scenario, fontsize=9)
        env.close()
    for ax, title in zip(axes[0], ("input pixels", "segmentation", "depth")):
        ax.set_title(title, fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.legend(handles=legend_handles(invalid=True), loc="outside lower center", ncol=4, fontsize=7, frameon=False)
    depth_colour_bar(fig, MAX_DEPTH, ax=axes[:, 2], shrink=0.6)
    fig.savefig(OUT)
    print(OUT)


if __name__ == "__main__":
    main()
