"""One palette and one legend for the segmentation classes, used by every picture of pfp_rl.

The classes are those of ``pfp_rl.envs.bev.CLASSES``, spelled out here (as ``pfp_rl.evaluation.baselines``
does) so that drawing a picture does not import highway-env; a test checks they agree. Pixels
without a value (negative labels, depth not visible, flow invalid) get :data:`INVALID_COLOUR`, a teal
grey that no class colour, depth colour (magma) or flow colour (full brightness) uses.

Examples:
    >>> import numpy as np
    >>> colour_classes(np.array([[0, 4]])).tolist()
    [[[46, 92, 46], [38, 139, 210]]]
    >>> [name for name, _ in legend_entries()][:3]
    ['off-road', 'road', 'lane marking']
"""
from __future__ import annotations

import colorsys

import numpy as np

__all__ = ["CLASS_COLOURS", "PALETTE", "INVALID_COLOUR", "INVALID_LABEL", "class_palette", "colour_classes",
           "legend_entries", "legend_handles"]

CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "off_road": (46, 92, 46),         # dark green
    "road": (110, 110, 116),          # grey
    "lane_marking": (245, 245, 235),  # off-white
    "vehicle": (220, 50, 47),         # red
    "ego": (38, 139, 210),            # blue
    "obstacle": (181, 137, 0),        # ochre
}
"""RGB of each class, in the order of ``pfp_rl.envs.bev.CLASSES``."""

PALETTE = np.array(list(CLASS_COLOURS.values()), dtype=np.uint8)
"""``CLASS_COLOURS`` as an array [K, 3] uint8, row k = class k."""

INVALID_COLOUR = np.array([70, 130, 140], dtype=np.uint8)
"""RGB [3] of pixels without a value: unlabelled segmentation, invisible depth, invalid flow."""

INVALID_LABEL = "no label / not visible"
"""The legend's name of :data:`INVALID_COLOUR`."""


def class_palette(num_classes: int = len(PALETTE)) -> np.ndarray:
    """The colour of each of ``num_classes`` classes: [num_classes, 3] uint8.

    A model configured with more classes than ``CLASS_COLOURS`` gets further colours of evenly spaced
    hues (golden-ratio steps), so every class stays drawable and the first ones keep their colours.
    """
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}.")
    hues = [(0.13 + 0.618 * i) % 1.0 for i in range(num_classes - len(PALETTE))]
    extra = np.array([colorsys.hsv_to_rgb(hue, 0.55, 0.85) for hue in hues]).reshape(-1, 3)
    return np.concatenate([PALETTE, (extra * 255).astype(np.uint8)])[:num_classes]


def colour_classes(labels, num_classes: int = len(PALETTE)) -> np.ndarray:
    """Class indices -> RGB in the palette; negative labels get :data:`INVALID_COLOUR`.

    Args:
        labels: a numpy array or torch tensor of class indices in ``[0, num_classes)``, or < 0.
        num_classes: K of the model (classes beyond ``CLASS_COLOURS`` as in :func:`class_palette`).

    Shapes:
        labels [*, H, W] int -> [*, H, W, 3] uint8
    """
    labels = np.asarray(labels.cpu() if hasattr(labels, "cpu") else labels).astype(np.int64)
    if labels.size and labels.max() >= num_classes:
        raise ValueError(f"labels hold class {int(labels.max())}, but num_classes is {num_classes}; "
                         f"pass the model's config.data.num_classes.")
    rgb = class_palette(num_classes)[labels.clip(0)]
    rgb[labels < 0] = INVALID_COLOUR
    return rgb


def legend_entries(num_classes: int = len(PALETTE), *, invalid: bool = False) -> list[tuple[str, np.ndarray]]:
    """(name, RGB [3] uint8) of each class, readable names ("lane marking"); then the invalid colour if asked."""
    names = [name.replace("_", " ").replace("off road", "off-road") for name in CLASS_COLOURS]
    names += [f"class {k}" for k in range(len(names), num_classes)]
    entries = list(zip(names[:num_classes], class_palette(num_classes)))
    return entries + [(INVALID_LABEL, INVALID_COLOUR)] if invalid else entries


def legend_handles(num_classes: int = len(PALETTE), *, invalid: bool = False) -> list:
    """The legend as matplotlib patches, for ``ax.legend(handles=...)`` (matplotlib is imported here)."""
    from matplotlib.patches import Patch

    return [Patch(facecolor=rgb / 255.0, edgecolor="0.3", linewidth=0.5, label=name)
            for name, rgb in legend_entries(num_classes, invalid=invalid)]
