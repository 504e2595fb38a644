"""Forecast figures: an egocentric frame with the true (green) and predicted (red) future link tracks.

:func:`draw_forecast` upscales the frame (224 px frames are too small to read otherwise; it can also crop
to the hands first), then draws per link the track of its image positions over the horizons: a thin
translucent line for each of the 56 links, a thicker line with a dot per horizon for the fingertips, a
ring at the last horizon so the direction of motion reads at a glance; true tracks wider underneath,
predicted on top. A strip under the frame carries the legend and the caller's labels (task, horizon
range), so no text covers the scene. :func:`contact_sheet` tiles several such images with titles;
:func:`save_png` writes atomically. PIL only.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from dexfuture.atomic import atomic_path

TRUE_RGB = (40, 220, 60)
PRED_RGB = (235, 40, 40)
TEXT_RGB = (235, 235, 235)
STRIP_RGB = (24, 24, 24)


@lru_cache(maxsize=8)
def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)  # scalable bundled font (needs FreeType)
    except (TypeError, OSError, ImportError):
        return ImageFont.load_default()


@lru_cache(maxsize=4)
def default_tip_links(num_links: int) -> tuple[int, ...]:
    """Fingertip indices of a flattened (hands × 28) link axis of ``num_links``: the MANO hand's tips
    repeated per hand; none when ``num_links`` is not a multiple of 28."""
    from dexfuture.sim.hands import get_hand

    per_hand = get_hand("mano", "right")
    n = per_hand.num_links
    if num_links % n:
        return ()
    return tuple(k * n + i for k in range(num_links // n) for i in per_hand.tip_indices)


def _track(draw: ImageDraw.ImageDraw, points: list[tuple[float, float]], rgba: tuple[int, int, int, int], *,
           width: int, radius: float, every_horizon: bool) -> None:  # fmt: skip
    """One link's track through ``points`` (canvas px, horizons in order): a line, dots at every horizon
    (``every_horizon``) or only at the last, and a ring at the last so the direction of motion reads."""
    if len(points) >= 2:
        draw.line(points, fill=rgba, width=width, joint="curve")
    for x, y in points[:-1] if every_horizon else ():
        draw.ellipse((x - radius, y - radius, x + radius, y + radius), fill=rgba)
    if points:
        x, y = points[-1]
        r = 1.8 * radius
        draw.ellipse((x - r, y - r, x + r, y + r), outline=rgba, width=max(1, width))


def _crop_box(uv: np.ndarray, w: int, h: int, margin_px: float) -> tuple[float, float, float, float]:
    """Box (left, top, right, bottom) in stored-image px around the finite, nearby points of ``uv`` plus
    ``margin_px``, with the frame's aspect ratio, inside the frame (the whole frame if nothing to frame)."""
    pts = uv.reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    pts = pts[(pts[:, 0] > -w) & (pts[:, 0] < 2 * w) & (pts[:, 1] > -h) & (pts[:, 1] < 2 * h)]
    if len(pts) == 0:
        return 0.0, 0.0, float(w), float(h)
    lo, hi = pts.min(axis=0) - margin_px, pts.max(axis=0) + margin_px
    box_w = min(float(w), max(hi[0] - lo[0], (hi[1] - lo[1]) * w / h, 8.0))
    box_h = box_w * h / w
    cu, cv = (lo + hi) / 2
    left = float(np.clip(cu - box_w / 2, 0.0, w - box_w))
    top = float(np.clip(cv - box_h / 2, 0.0, h - box_h))
    return left, top, left + box_w, top + box_h


def draw_forecast(
    rgb: np.ndarray,
    true_uv: np.ndarray,
    pred_uv: np.ndarray,
    *,
    scale: int = 3,
    tip_links: Sequence[int] | None = None,
    title: str | None = None,
    horizons: Sequence[int] | None = None,
    fps: float = 60.0,
    crop_margin_px: float | None = None,
) -> Image.Image:
    """The frame ``rgb`` (H, W, 3) uint8 upscaled ``scale`` times with the future link tracks drawn on it.

    ``true_uv`` / ``pred_uv`` (M, L, 2): image positions in px of the *stored* frame (u right, v down) of L
    links at M horizons (e.g. a window's ``future/link_uv`` reshaped to (M, 56, 2)); true in green, drawn
    wider underneath, predicted in red on top (where they agree, red sits inside green). ``tip_links``
    (indices into L; default the MANO fingertips of every hand) get a dot per horizon and full opacity;
    the other links a thin translucent line. ``title`` (e.g. the task) and ``horizons`` (control steps,
    shown as a range and in ms at ``fps``) go in the legend strip below the frame. ``crop_margin_px``: crop
    the frame to the tracks plus this margin (stored-image px, the frame's aspect ratio kept) and zoom
    it to the same size; None keeps the whole frame. Returns an RGB image W·scale wide and H·scale plus
    the legend strip high."""
    frame = np.asarray(rgb)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
    true_uv, pred_uv = np.asarray(true_uv, np.float64), np.asarray(pred_uv, np.float64)
    if true_uv.ndim != 3 or true_uv.shape[-1] != 2 or pred_uv.shape != true_uv.shape:
        raise ValueError(f"true_uv and pred_uv must both be (M, L, 2), got {true_uv.shape} and {pred_uv.shape}")
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    h, w = frame.shape[:2]
    left, top, right, bottom = 0.0, 0.0, float(w), float(h)
    if crop_margin_px is not None:
        left, top, right, bottom = _crop_box(np.concatenate([true_uv, pred_uv]), w, h, crop_margin_px)
    zoom = w * scale / (right - left)  # canvas px per stored-image px (= scale without a crop)
    num_links = true_uv.shape[1]
    tips = set(default_tip_links(num_links) if tip_links is None else tip_links)

    base = Image.fromarray(frame).resize(
        (w * scale, h * scale), Image.Resampling.BILINEAR, box=(left, top, right, bottom)
    )
    base = base.convert("RGBA")
    overlay = Image.new("RGBA", base.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)

    def canvas(uv: np.ndarray) -> list[tuple[float, float]]:
        ok = np.isfinite(uv).all(axis=1)
        return [((u - left) * zoom, (v - top) * zoom) for u, v in uv[ok]]

    order = sorted(range(num_links), key=lambda i: i in tips)  # tips last, above the rest
    for uv, colour, grow in ((true_uv, TRUE_RGB, 1.6), (pred_uv, PRED_RGB, 1.0)):  # predicted on top
        for link in order:
            tip = link in tips
            rgba = (*colour, 255 if tip else 150)
            _track(draw, canvas(uv[:, link]), rgba, width=max(1, round((scale if tip else scale / 3) * grow)),
                   radius=(0.9 * scale if tip else 0.5 * scale) * grow, every_horizon=tip)  # fmt: skip
    image = Image.alpha_composite(base, overlay).convert("RGB")

    font_px = max(11, 4 * scale + 2)
    font = _font(font_px)
    lines = [title] if title else []
    if horizons is not None and len(horizons):
        hs = [int(x) for x in horizons]
        lines.append(f"h = {hs[0]}..{hs[-1]} steps ({1000 * hs[0] / fps:.0f}-{1000 * hs[-1] / fps:.0f} ms), "
                     f"{len(hs)} horizons")  # fmt: skip
    legend_row = font_px + 8
    strip_h = legend_row * (1 + len(lines)) + 6
    out = Image.new("RGB", (image.width, image.height + strip_h), STRIP_RGB)
    out.paste(image, (0, 0))
    d = ImageDraw.Draw(out)
    y, x = image.height + 4, 6
    mid = y + font_px // 2 + 1
    for colour, label in ((TRUE_RGB, "true"), (PRED_RGB, "predicted")):
        r = max(3, font_px // 3)
        d.line((x, mid, x + 3 * r, mid), fill=colour, width=max(2, scale))
        d.ellipse((x + 3 * r, mid - r, x + 5 * r, mid + r), outline=colour, width=2)
        x += 5 * r + 4
        d.text((x, y), label, fill=TEXT_RGB, font=font)
        x += int(d.textlength(label, font=font)) + 14
    hint = "dots: fingertips per horizon; ring: last horizon"
    if x + d.textlength(hint, font=font) > out.width - 6:  # no room beside the swatches: its own row
        out = _taller(out, legend_row)
        d = ImageDraw.Draw(out)
        x, y = 6, y + legend_row
    d.text((x, y), hint, fill=TEXT_RGB, font=font)
    for line in lines:
        y += legend_row
        d.text((6, y), line, fill=TEXT_RGB, font=font)
    return out


def _taller(image: Image.Image, extra_px: int) -> Image.Image:
    out = Image.new("RGB", (image.width, image.height + extra_px), STRIP_RGB)
    out.paste(image, (0, 0))
    return out


def contact_sheet(images: Sequence[Image.Image], titles: Sequence[str] | None = None, cols: int = 3, *,
                  pad: int = 8, font_px: int = 16) -> Image.Image:  # fmt: skip
    """Tile ``images`` row-major, ``cols`` per row, each cell the size of the largest image with its title
    above it (``titles`` one per image, or None)."""
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    if titles is not None and len(titles) != len(images):
        raise ValueError(f"{len(titles)} titles for {len(images)} images")
    cols = max(1, min(int(cols), len(images)))
    rows = -(-len(images) // cols)
    cell_w = max(im.width for im in images)
    cell_h = max(im.height for im in images)
    title_h = font_px + 8 if titles else 0
    sheet = Image.new("RGB", (pad + cols * (cell_w + pad), pad + rows * (cell_h + title_h + pad)), (12, 12, 12))
    draw, font = ImageDraw.Draw(sheet), _font(font_px)
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        x, y = pad + c * (cell_w + pad), pad + r * (cell_h + title_h + pad)
        if titles:
            draw.text((x, y), str(titles[k]), fill=TEXT_RGB, font=font)
        sheet.paste(im.convert("RGB"), (x, y + title_h))
    return sheet


def save_png(image: Image.Image, path: str | os.PathLike) -> None:
    """Write ``image`` as PNG at ``path`` atomically (parents created)."""
    with atomic_path(path, suffix=".png") as tmp:
        image.save(tmp, format="PNG")
