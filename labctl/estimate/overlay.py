"""What the estimator saw, drawn over the frame: drum circles, fitted surfaces, θ and quality.

:func:`draw_overlay` returns an RGB Pillow image of the frame (reduced to at most
``max_width_px`` across, so a 6000 × 4000 frame gives a PNG of a few MB) with, per drum,

* the cavity circle, coloured by quality (green ``ok``, orange ``poor_fit``, blue
  ``suspension``, grey ``out_of_frame``);
* the fitted free surface as a line over the part of the chord that was fitted (the
  central ``window_fraction`` of the chord), in red;
* a label ``index: θ ± σ°`` and the quality flag.

:func:`write_overlay` saves it as PNG atomically (a temporary file in the same directory,
then a rename), so a reader such as a live web page never sees half a file.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from labctl.atomic import write_atomic
from labctl.estimate.tracker import DrumEstimate
from labctl.quality import Quality

COLOURS: dict[str, tuple[int, int, int]] = {
    Quality.OK: (40, 200, 60),
    Quality.POOR_FIT: (255, 150, 0),
    Quality.SUSPENSION: (60, 140, 255),
    Quality.OUT_OF_FRAME: (150, 150, 150),
    Quality.MISSING: (150, 150, 150),
}
SURFACE_COLOUR = (255, 40, 40)


def surface_segment(
    d: DrumEstimate, window_fraction: float = 0.7
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """End points (x, y) px of the fitted part of drum ``d``'s chord, or ``None``.

    The chord is the line at image angle ``theta_image_deg`` whose distance from the
    centre along the downward normal is ``offset_px``; the fitted part is its central
    ``window_fraction``.
    """
    if d.theta_image_deg is None or d.offset_px is None or not math.isfinite(d.center_px[0]):
        return None
    th = math.radians(d.theta_image_deg)
    nx, ny = math.sin(th), math.cos(th)
    tx, ty = math.cos(th), -math.sin(th)
    off = d.offset_px
    if abs(off) >= d.radius_px:
        return None
    half = window_fraction * math.sqrt(d.radius_px**2 - off**2)
    fx, fy = d.center_px[0] + off * nx, d.center_px[1] + off * ny
    return (fx - half * tx, fy - half * ty), (fx + half * tx, fy + half * ty)


def draw_overlay(
    image: NDArray[Any],
    drums: Sequence[DrumEstimate],
    *,
    window_fraction: float = 0.7,
    max_width_px: int = 2000,
) -> Image.Image:
    """The frame with every drum's circle, fitted surface, θ and quality (RGB)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    base = Image.fromarray(a[..., :3] if a.ndim == 3 else a).convert("RGB")
    scale = min(1.0, max_width_px / base.width)
    if scale < 1.0:
        base = base.resize((round(base.width * scale), round(base.height * scale)))
    draw = ImageDraw.Draw(base)
    r_med = float(np.median([d.radius_px for d in drums])) * scale if drums else 20.0
    width = max(1, round(r_med / 30))
    font_px = max(11, round(r_med / 2.4))
    font = ImageFont.load_default(size=font_px)
    for d in drums:
        if not math.isfinite(d.center_px[0]):
            continue
        cx, cy, r = d.center_px[0] * scale, d.center_px[1] * scale, d.radius_px * scale
        colour = COLOURS.get(d.quality, (150, 150, 150))
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline=colour, width=width)
        seg = surface_segment(d, window_fraction)
        if seg is not None:
            (x1, y1), (x2, y2) = seg
            draw.line(
                (x1 * scale, y1 * scale, x2 * scale, y2 * scale),
                fill=SURFACE_COLOUR,
                width=width + 1,
            )
        if d.theta_deg is not None and d.sigma_deg is not None:
            label = f"{d.index}: {d.theta_deg:+.2f}±{d.sigma_deg:.2f}°"
        else:
            label = f"{d.index}: —"
        # Above the circle, or below it where the frame's top edge is; never off the left.
        lx = max(2.0, cx - r)
        ly = cy - r - 2.3 * font_px if cy - r - 2.3 * font_px >= 0 else cy + r + 0.2 * font_px
        for k, text in enumerate((label, str(d.quality))):
            draw.text(
                (lx, ly + 1.15 * k * font_px),
                text,
                fill=colour,
                font=font,
                stroke_width=max(1, width // 2),
                stroke_fill=(0, 0, 0),
            )
    return base


def write_overlay(path: str | os.PathLike[str], overlay: Image.Image) -> Path:
    """Save ``overlay`` as PNG at ``path``, replacing any old file atomically."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    png = io.BytesIO()
    overlay.save(png, format="PNG", compress_level=1)  # 4× faster than the default
    write_atomic(target, png.getvalue(), mode=0o644)
    return target
