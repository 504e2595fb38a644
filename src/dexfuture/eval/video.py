"""Videos and contact sheets from recorded episodes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw

from dexfuture.atomic import atomic_path
from dexfuture.data.io import DatasetError, DemoDataset


def write_mp4(frames_rgb: np.ndarray, out: str | Path, fps: float = 60.0) -> Path:
    """Write (T, H, W, 3) uint8 frames as an H.264 mp4 (atomically: temp file, then rename)."""
    out = Path(out)
    with atomic_path(out, suffix=".mp4") as tmp:
        with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=16) as w:
            for f in frames_rgb:
                w.append_data(np.ascontiguousarray(f))
    return out


def draw_ghost(frame_rgb: np.ndarray, uv: np.ndarray, *, radius: float = 1.5) -> np.ndarray:
    """The predicted future drawn over a frame: ``uv (M, L, 2)`` px of L points at M horizons (nearest first),
    as translucent dots from yellow (soon) to red (the last horizon) → a new (H, W, 3) uint8 frame."""
    img = Image.fromarray(np.ascontiguousarray(frame_rgb)).convert("RGBA")
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    m = len(uv)
    for j, points in enumerate(np.asarray(uv, np.float64)):
        f = j / max(m - 1, 1)
        colour = (255, int(230 * (1 - f)), 0, 150)
        for u, v in points:
            if np.isfinite(u) and np.isfinite(v):
                draw.ellipse([u - radius, v - radius, u + radius, v + radius], fill=colour)
    return np.asarray(Image.alpha_composite(img, layer).convert("RGB"))


def episode_video(dataset: DemoDataset, episode: int, out: str | Path) -> Path:
    if not dataset.has_images:
        raise DatasetError(f"{dataset.path}: dataset has no rgb field (generated without images)")
    rgb = dataset.episode(episode, fields=["rgb"])["rgb"]
    return write_mp4(rgb, out, fps=dataset.fps)


def _use_frame(meta: dict, length: int) -> int:
    """A frame in the middle of the demo's tool-use phase (phase index 2), else the middle frame."""
    phase = np.asarray(meta.get("phase", []))
    idx = np.flatnonzero(phase == 2)
    return int(idx[len(idx) // 2]) if len(idx) else length // 2


def contact_sheet(
    dataset: DemoDataset, out: str | Path, *, episodes: Sequence[int] | None = None, scale: int = 1
) -> Path:
    """One PNG: a tool-use frame of the first episode of every task (or of ``episodes``), labelled."""
    if not dataset.has_images:
        raise DatasetError(f"{dataset.path}: dataset has no rgb field (generated without images)")
    if episodes is None:
        first: dict[str, int] = {}
        for i, ep in enumerate(dataset.episodes):
            first.setdefault(ep["task"], i)
        episodes = list(first.values())
    tiles = []
    for i in episodes:
        meta = dataset.episodes[i]
        t = _use_frame(meta, meta["length"])
        img = Image.fromarray(dataset.episode(i, fields=["rgb"])["rgb"][t])
        if scale != 1:
            img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        label = f"{meta['task']} ({meta.get('paper_id', '')}) t={t / dataset.fps:.1f}s"
        draw.rectangle([0, 0, img.width, 14], fill=(0, 0, 0))
        draw.text((3, 2), label, fill=(255, 255, 255))
        tiles.append(img)
    cols = min(4, len(tiles))
    rows = (len(tiles) + cols - 1) // cols
    w, h = tiles[0].size
    sheet = Image.new("RGB", (cols * w, rows * h), (20, 20, 20))
    for k, tile in enumerate(tiles):
        sheet.paste(tile, ((k % cols) * w, (k // cols) * h))
    out = Path(out)
    with atomic_path(out, suffix=".png") as tmp:
        sheet.save(tmp)
    return out
