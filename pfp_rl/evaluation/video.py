"""Labelled animation frames and a compact GIF writer (numpy and Pillow; no model code).

A frame is built from RGB panels [h, w, 3] uint8: :func:`titled` puts a title above a panel,
:func:`row` and :func:`column` lay panels out with white gaps, :func:`text_line` writes a caption
and :func:`legend_strip` the class legend of :mod:`pfp_rl.evaluation.palette`. :func:`write_gif` saves the
frames with one global palette: the class colours, the invalid colour and the text colours stay
exact, the remaining entries are a median cut of the frames, without dithering.

Text is drawn without anti-aliasing: it adds no colours to the palette and stays crisp.

Examples:
    >>> import numpy as np
    >>> panel = np.zeros((32, 48, 3), np.uint8)
    >>> frame = column([text_line("step 1", 100), row([titled(panel, "view"), titled(panel, "+1 s")])])
    >>> frame.shape
    (64, 100, 3)
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pfp_rl.evaluation.palette import INVALID_COLOUR, PALETTE, class_palette, legend_entries

__all__ = ["BACKGROUND", "TEXT", "ALERT", "LINE_HEIGHT", "text_line", "text_width", "titled", "row", "column",
           "upscale", "panel_upscale", "legend_strip", "write_gif"]

BACKGROUND = (255, 255, 255)
TEXT = (20, 20, 20)
ALERT = (200, 0, 0)
"""Colour of warnings in captions (a collision, leaving the road)."""
LINE_HEIGHT = 15
_FONT_SIZE = 11
_GAP = 2


@lru_cache(maxsize=None)
def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=_FONT_SIZE)


def text_line(text: str, width: int, *, colour: tuple[int, int, int] = TEXT) -> np.ndarray:
    """``text`` on one white line, left-aligned, clipped at ``width``.

    Shapes:
        -> [LINE_HEIGHT, width, 3] uint8
    """
    image = Image.new("RGB", (width, LINE_HEIGHT), BACKGROUND)
    draw = ImageDraw.Draw(image)
    draw.fontmode = "1"  # no anti-aliasing
    draw.text((2, 1), text, fill=colour, font=_font())
    return np.asarray(image)


def text_width(text: str) -> int:
    """Pixels that :func:`text_line` needs for ``text``."""
    return int(_font().getlength(text)) + 4


def titled(panel: np.ndarray, title: str) -> np.ndarray:
    """``panel`` with ``title`` on a line above it.

    Shapes:
        panel [h, w, 3] uint8 -> [LINE_HEIGHT + h, w, 3] uint8
    """
    return np.concatenate([text_line(title, panel.shape[1]), panel], axis=0)


def _blank(height: int, width: int) -> np.ndarray:
    return np.full((height, width, 3), BACKGROUND, np.uint8)


def row(panels: list[np.ndarray], *, gap: int = _GAP) -> np.ndarray:
    """Panels side by side, top-aligned, ``gap`` white pixels apart.

    Shapes:
        panels [h_i, w_i, 3] uint8 -> [max h_i, sum w_i + gaps, 3] uint8
    """
    height = max(p.shape[0] for p in panels)
    padded = [np.concatenate([p, _blank(height - p.shape[0], p.shape[1])]) for p in panels]
    spaced = [x for p in padded for x in (p, _blank(height, gap))][:-1]
    return np.concatenate(spaced, axis=1)


def column(panels: list[np.ndarray], *, gap: int = _GAP) -> np.ndarray:
    """Panels one below the other, left-aligned, ``gap`` white pixels apart.

    Shapes:
        panels [h_i, w_i, 3] uint8 -> [sum h_i + gaps, max w_i, 3] uint8
    """
    width = max(p.shape[1] for p in panels)
    padded = [np.concatenate([p, _blank(p.shape[0], width - p.shape[1])], axis=1) for p in panels]
    spaced = [x for p in padded for x in (p, _blank(gap, width))][:-1]
    return np.concatenate(spaced, axis=0)


def upscale(image: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement, so small views stay sharp.

    Shapes:
        image [*, h, w, 3] -> [*, factor h, factor w, 3]
    """
    return image.repeat(factor, axis=-3).repeat(factor, axis=-2)


def panel_upscale(width: int, *, target: int = 128) -> int:
    """The nearest-neighbour factor that makes a view of ``width`` pixels at least ``target`` wide, so a
    panel title fits above it (64 -> 2, 32 -> 4)."""
    return max(1, math.ceil(target / width))


def legend_strip(width: int, num_classes: int = len(PALETTE), *, invalid: bool = False) -> np.ndarray:
    """The class legend (a swatch and a name per class) in lines of at most ``width`` pixels.

    Shapes:
        -> [lines * LINE_HEIGHT, width, 3] uint8
    """
    lines: list[list[tuple[str, np.ndarray]]] = [[]]
    used = 0
    for name, rgb in legend_entries(num_classes, invalid=invalid):
        need = LINE_HEIGHT + text_width(name) + 6
        if lines[-1] and used + need > width:
            lines.append([])
            used = 0
        lines[-1].append((name, rgb))
        used += need
    image = Image.new("RGB", (width, LINE_HEIGHT * len(lines)), BACKGROUND)
    draw = ImageDraw.Draw(image)
    draw.fontmode = "1"
    for i, entries in enumerate(lines):
        x, y = 2, i * LINE_HEIGHT
        for name, rgb in entries:
            draw.rectangle([x, y + 2, x + LINE_HEIGHT - 5, y + LINE_HEIGHT - 3], fill=tuple(int(c) for c in rgb),
                           outline=TEXT)
            draw.text((x + LINE_HEIGHT - 1, y + 1), name, fill=TEXT, font=_font())
            x += LINE_HEIGHT + text_width(name) + 6
    return np.asarray(image)


def _packed(rgb: np.ndarray) -> np.ndarray:
    """RGB [*, 3] uint8 -> one int32 per colour [*]."""
    return (rgb.astype(np.int32) * np.array([1 << 16, 1 << 8, 1], np.int32)).sum(-1)


def _global_palette(frames: list[np.ndarray], colours: int, exact: np.ndarray) -> np.ndarray:
    """``exact`` colours [E, 3], then a median cut of the other colours of every 8th frame: [<= colours, 3] uint8.

    The cut leaves out pixels already in ``exact`` (the label panels), so its entries go to the
    photo-like panels (the ego's view, depth, flow).
    """
    pixels = np.concatenate([f.reshape(-1, 3) for f in frames[:: max(1, len(frames) // 8)]])
    others = pixels[~np.isin(_packed(pixels), _packed(exact))]
    if len(others) == 0 or colours <= len(exact):
        return exact[:colours]
    cut = Image.fromarray(others[:, None]).quantize(colours - len(exact), method=Image.Quantize.MEDIANCUT,
                                                     dither=Image.Dither.NONE)
    adaptive = np.array(cut.getpalette()[: 3 * len(cut.getcolors())], np.uint8).reshape(-1, 3)
    return np.concatenate([exact, adaptive])


def _nearest_indices(frames: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """The index of the nearest ``palette`` colour of every pixel; a colour in the palette maps to itself.

    Pillow's own mapping is approximate (white became (253, 250, 249)), so each distinct colour of
    the frames is matched here exactly, by squared RGB distance.

    Shapes:
        frames [N, H, W, 3] uint8, palette [P, 3] uint8 -> [N, H, W] uint8
    """
    distinct, inverse = np.unique(_packed(frames), return_inverse=True)
    rgb = np.stack([distinct >> 16, (distinct >> 8) & 255, distinct & 255], -1)
    distance = ((rgb[:, None, :] - palette[None].astype(np.int32)) ** 2).sum(-1)
    return distance.argmin(1).astype(np.uint8)[inverse].reshape(frames.shape[:-1])


def write_gif(path: str | Path, frames: list[np.ndarray], *, frame_ms: float, colours: int = 48,
              num_classes: int = len(PALETTE)) -> Path:
    """Save ``frames`` as a looping GIF with one palette of ``colours`` (<= 256) entries; returns the path.

    The class colours of ``num_classes`` classes, the invalid colour, white and the text colours keep
    their exact values, so a class in the GIF has the legend's colour.

    Shapes:
        frames: list of [H, W, 3] uint8, all of one size
    """
    if not frames:
        raise ValueError(f"write_gif({str(path)!r}) got no frames.")
    if any(f.dtype != np.uint8 or f.shape != frames[0].shape or f.shape[-1] != 3 for f in frames):
        raise ValueError(f"write_gif({str(path)!r}) needs RGB uint8 frames [H, W, 3] of one size, got "
                         f"{sorted({(f.shape, str(f.dtype)) for f in frames})}.")
    exact = np.concatenate([class_palette(num_classes), INVALID_COLOUR[None],
                            np.array([BACKGROUND, TEXT, ALERT], np.uint8)])
    palette = _global_palette(frames, min(colours, 256), exact)
    entries = palette.flatten().tolist() + [0] * (3 * (256 - len(palette)))
    images = []
    for indices in _nearest_indices(np.stack(frames), palette):
        image = Image.fromarray(indices, mode="P")
        image.putpalette(entries)
        images.append(image)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=frame_ms, loop=0, optimize=False)
    return path
