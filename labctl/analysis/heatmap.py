"""Displacement heat maps: where in a drum the pile moves, from the stored frames.

A map is the root-mean-square difference of consecutive frames (a short lag) averaged over
a window, per pixel, in grey levels (DN): still pixels show only the camera's noise, moving
grains show more. The window starts where the fast avalanche ends (the creep onset) and
lasts ``window_s`` seconds; only frame pairs at most ``max_lag_s`` apart are used, and if
fewer than ``min_pairs`` qualify, the first ``min_pairs`` consecutive pairs from the window
start are taken whatever their lag (a sparse record).

Finding the drums. The stored drum geometry was measured on the flat pile before the tilt;
during the record the drums have turned with the stage by θ_start about the stage axis,
whose position in the image is not stored. The drum constellation is therefore rotated by
θ_start (both senses are tried) and placed by cross-correlating a template of its rims with
the edge strength of the window's mean frame; the better of the two senses wins.

Depth. In each drum the free surface is the line at the measured angle θ + roll (the
image angle, θ being the drum's mean θ over the window) through the point where the mean
frame's brightness, profiled along the surface normal, is halfway between the clear fluid
above and the pile below. Depth is the distance below that line, in pixels; the bead
diameter in pixels follows from the protocol's drum diameter (µm) and the drum radius (px).

Numbers (per drum and averaged): the mean map level in the fluid (depth < −3 px), in the
top band (−1.5 px to ``top_beads`` bead diameters deep) and deep in the pile (more than
``deep_beads`` diameters: the textured pile's own noise floor), and the width of the
activity peak at the surface (full width at half maximum above the deep level, in bead
diameters). Creep confined to the top grains shows as a narrow band at the surface well
above the deep pile, which stays at its noise floor.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from labctl.store import Avalanche

FloatArray = NDArray[np.float64]

MIN_PEAK_DN = 0.5
"""Smallest rise of the activity profile above the deep-pile level counted as a band, DN."""


@dataclass(frozen=True)
class DrumMap:
    """The heat map of one drum.

    ``rms_dn`` (h, w) RMS frame difference, DN (NaN outside the drum); ``depth_px`` (h, w)
    depth below the free surface, px; ``origin_px`` (x, y) of the crop's corner in the
    frame; ``centre_px`` the drum centre in the frame; ``radius_px``; ``surface_angle_deg``
    the free surface's image angle; the three activity levels (DN); ``band_px`` the full
    width at half maximum of the activity peak at the surface above the deep level (px,
    NaN without a peak); ``profile_depth_px``/``profile_dn`` the map averaged in
    1 px depth bins.
    """

    drum: int
    rms_dn: FloatArray
    depth_px: FloatArray
    origin_px: tuple[int, int]
    centre_px: tuple[float, float]
    radius_px: float
    surface_angle_deg: float
    fluid_dn: float
    top_dn: float
    deep_dn: float
    band_px: float
    profile_depth_px: FloatArray
    profile_dn: FloatArray


@dataclass(frozen=True)
class HeatMap:
    """Heat maps of every drum of one avalanche over one window.

    ``t_from_s``/``t_to_s`` the window (s since the tilt ended); ``n_pairs`` frame pairs;
    ``lag_min_s``/``lag_max_s`` their lags; ``bead_px`` the bead diameter in pixels;
    ``top_band_px`` and ``deep_from_px`` the depths that bound the bands; ``rotation_deg``
    the sense in which the constellation was turned; ``registration_score`` the template
    peak over its background (≫ 1 when the drums were found); ``mean_frame`` the window's
    mean frame (DN).
    """

    t_from_s: float
    t_to_s: float
    n_pairs: int
    lag_min_s: float
    lag_max_s: float
    bead_px: float
    top_band_px: float
    deep_from_px: float
    rotation_deg: float
    registration_score: float
    drums: tuple[DrumMap, ...]
    mean_frame: FloatArray

    @property
    def fluid_dn(self) -> float:
        return float(np.nanmean([d.fluid_dn for d in self.drums]))

    @property
    def top_dn(self) -> float:
        return float(np.nanmean([d.top_dn for d in self.drums]))

    @property
    def deep_dn(self) -> float:
        return float(np.nanmean([d.deep_dn for d in self.drums]))

    @property
    def band_beads_ci95(self) -> tuple[float, float]:
        """95 % interval of the drums' mean active-band width, bead diameters (Student t
        over the drums that show a band; NaN with fewer than two)."""
        from labctl.analysis.alpha import robust_summary

        s = robust_summary([d.band_px / self.bead_px for d in self.drums], z=math.inf)
        return s.ci95

    @property
    def band_beads(self) -> float:
        """Median width of the active surface band over the drums, bead diameters (NaN
        when no drum shows one)."""
        widths = [d.band_px for d in self.drums if math.isfinite(d.band_px)]
        return float(np.median(widths)) / self.bead_px if widths else math.nan


def decode_frame(data: bytes) -> FloatArray:
    """A stored frame's bytes (JPEG or any format Pillow reads) as grey levels, DN."""
    return np.asarray(decode_grey(data), dtype=np.float64)


def decode_grey(data: bytes) -> NDArray[np.uint8]:
    """A stored frame's bytes as 8-bit grey levels (DN)."""
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("L"), dtype=np.uint8)


DECODE_THREADS = 4
"""Frames decoded in parallel (the JPEG decoder releases the interpreter lock)."""
DECODE_CHUNK = 16
"""Frames decoded and held at a time."""


def _decode_all(av: Avalanche, indices: Sequence[int]) -> dict[int, NDArray[np.uint8]]:
    """The frames ``indices`` of ``av`` as 8-bit grey images, read in order, decoded in
    parallel."""
    from concurrent.futures import ThreadPoolExecutor

    raw = [(k, av.frame(k)) for k in indices]
    workers = max(1, min(DECODE_THREADS, os.cpu_count() or 1, len(raw)))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        images = list(pool.map(decode_grey, [data for _, data in raw]))
    return {k: im for (k, _), im in zip(raw, images, strict=True)}


def burst_pairs(
    time_s: NDArray[np.float64], at_s: float, frames: int, interval_s: float
) -> list[tuple[int, int]]:
    """Consecutive frame pairs (i, i + 1) of a burst: the ``frames`` frames from its first
    capture (a camera slower than ``interval_s`` stretches the burst, so frames are counted,
    not a time span), pairs at most twice the burst's spacing apart."""
    t = np.asarray(time_s, dtype=np.float64)
    first = int(np.searchsorted(t, at_s - 0.5 * interval_s))
    inside = np.arange(first, min(first + frames, t.size))
    if inside.size < 2:
        return []
    lag = max(interval_s, float(np.median(np.diff(t[inside]))))
    return [(int(i), int(i) + 1) for i in inside[:-1] if t[i + 1] - t[i] <= 2.0 * lag]


def select_pairs(
    time_s: NDArray[np.float64],
    t_from_s: float,
    window_s: float,
    max_lag_s: float,
    min_pairs: int,
) -> list[tuple[int, int]]:
    """Consecutive frame pairs (i, i + 1) for the window (see the module docstring)."""
    t = np.asarray(time_s, dtype=np.float64)
    idx = [
        i
        for i in range(t.size - 1)
        if t[i] >= t_from_s and t[i + 1] <= t_from_s + window_s and t[i + 1] - t[i] <= max_lag_s
    ]
    if len(idx) >= min_pairs:
        return [(i, i + 1) for i in idx]
    start = int(np.searchsorted(t, t_from_s))
    start = max(min(start, t.size - 1 - min_pairs), 0)
    return [(i, i + 1) for i in range(start, min(start + min_pairs, t.size - 1))]


def _rotate(dx: FloatArray, dy: FloatArray, psi_deg: float) -> tuple[FloatArray, FloatArray]:
    """Turn image vectors by ψ, counter-clockwise on screen for ψ > 0 (y points down)."""
    c, s = math.cos(math.radians(psi_deg)), math.sin(math.radians(psi_deg))
    return dx * c + dy * s, -dx * s + dy * c


def _edges(img: FloatArray) -> FloatArray:
    gy, gx = np.gradient(img)
    mag = np.hypot(gx, gy)
    return np.asarray(mag - mag.mean(), dtype=np.float64)


def _ring_template(
    shape: tuple[int, int], xs: FloatArray, ys: FloatArray, radii: FloatArray
) -> FloatArray:
    h, w = shape
    tpl = np.zeros(shape)
    for x, y, r in zip(xs, ys, radii, strict=True):
        x0, x1 = max(int(x - r - 3), 0), min(int(x + r + 4), w)
        y0, y1 = max(int(y - r - 3), 0), min(int(y + r + 4), h)
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dist = np.hypot(xx - x, yy - y)
        tpl[y0:y1, x0:x1] += np.exp(-0.5 * ((dist - r) / 1.2) ** 2)
    return np.asarray(tpl - tpl.mean(), dtype=np.float64)


def locate_drums(
    mean_frame: FloatArray, av: Avalanche
) -> tuple[FloatArray, FloatArray, float, float]:
    """Drum centres (x, y px) in the record's frames, the rotation used, and the score."""
    g = av.drum_geometry
    cx0 = np.asarray(g.centre_x_px, dtype=np.float64)
    cy0 = np.asarray(g.centre_y_px, dtype=np.float64)
    radii = np.asarray(g.radius_px, dtype=np.float64)
    h, w = mean_frame.shape
    spectrum = np.fft.rfft2(_edges(mean_frame))
    mx, my = float(cx0.mean()), float(cy0.mean())
    best: tuple[float, FloatArray, FloatArray, float] | None = None
    for psi in (av.theta_start_deg, -av.theta_start_deg):
        dx, dy = _rotate(cx0 - mx, cy0 - my, psi)
        xs, ys = dx + w / 2.0, dy + h / 2.0
        tpl = _ring_template((h, w), xs, ys, radii)
        corr = np.fft.irfft2(spectrum * np.conj(np.fft.rfft2(tpl)), s=(h, w))
        k = int(np.argmax(corr))
        sy, sx = divmod(k, w)
        sy = sy - h if sy > h // 2 else sy
        sx = sx - w if sx > w // 2 else sx
        score = float((corr.flat[k] - corr.mean()) / max(float(corr.std()), 1e-12))
        if best is None or score > best[0]:
            best = (score, xs + sx, ys + sy, psi)
        if av.theta_start_deg == 0.0:
            break
    assert best is not None
    return best[1], best[2], best[3], best[0]


def _surface_offset(mean_crop: FloatArray, u: FloatArray, inside: NDArray[np.bool_]) -> float:
    """Position along the normal (px) where the mean brightness is halfway fluid→pile."""
    uu, vals = u[inside], mean_crop[inside]
    edges = np.arange(math.floor(uu.min()), math.ceil(uu.max()) + 1.0)
    which = np.digitize(uu, edges)
    centres, levels = [], []
    for b in range(1, edges.size):
        sel = which == b
        if sel.sum() >= 3:
            centres.append(0.5 * (edges[b - 1] + edges[b]))
            levels.append(float(np.median(vals[sel])))
    c, lv = np.asarray(centres), np.asarray(levels)
    if c.size < 6:
        return 0.0
    q = max(c.size // 5, 1)
    fluid, pile = float(np.median(lv[:q])), float(np.median(lv[-q:]))
    half = 0.5 * (fluid + pile)
    # First crossing below half going into the pile (larger u).
    darker = np.flatnonzero((lv[:-1] - half) * (lv[1:] - half) <= 0)
    if darker.size == 0:
        return 0.0
    i = int(darker[np.argmin(np.abs(c[darker]))])
    x0, x1, y0, y1 = c[i], c[i + 1], lv[i], lv[i + 1]
    return float(x0 if y1 == y0 else x0 + (half - y0) * (x1 - x0) / (y1 - y0))


def drum_heat_map(
    index: int,
    diff_sq: FloatArray,
    mean_frame: FloatArray,
    centre: tuple[float, float],
    radius_px: float,
    surface_angle_deg: float,
    bead_px: float,
    top_beads: float,
    deep_beads: float,
) -> DrumMap:
    """Crop, depth and activity levels of one drum (``diff_sq`` mean squared difference)."""
    h, w = mean_frame.shape
    half = math.ceil(radius_px + 3)
    cx, cy = round(centre[0]), round(centre[1])
    x0, y0 = max(cx - half, 0), max(cy - half, 0)
    x1, y1 = min(cx + half + 1, w), min(cy + half + 1, h)
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    dx, dy = xx - centre[0], yy - centre[1]
    inside = np.hypot(dx, dy) < radius_px - 1.5
    beta = math.radians(surface_angle_deg)
    u = dx * math.sin(beta) + dy * math.cos(beta)  # along the normal, into the pile
    mean_crop = mean_frame[y0:y1, x0:x1]
    depth = u - _surface_offset(mean_crop, u, inside)
    rms = np.sqrt(diff_sq[y0:y1, x0:x1])
    rms = np.where(inside, rms, np.nan)
    top_px, deep_px = top_beads * bead_px, deep_beads * bead_px
    d_in, a_in = depth[inside], rms[inside]

    def level(sel: NDArray[np.bool_]) -> float:
        return float(np.mean(a_in[sel])) if np.any(sel) else math.nan

    fluid = level(d_in < -3.0)
    top = level((d_in >= -1.5) & (d_in <= top_px))
    deep = level(d_in > deep_px)
    bins = np.arange(math.floor(d_in.min()), math.ceil(d_in.max()) + 1.0)
    which = np.digitize(d_in, bins)
    prof_d, prof_a = [], []
    for b in range(1, bins.size):
        sel = which == b
        if np.any(sel):
            prof_d.append(0.5 * (bins[b - 1] + bins[b]))
            prof_a.append(float(np.mean(a_in[sel])))
    return DrumMap(
        drum=index,
        rms_dn=np.asarray(rms, dtype=np.float64),
        depth_px=np.asarray(depth, dtype=np.float64),
        origin_px=(x0, y0),
        centre_px=centre,
        radius_px=radius_px,
        surface_angle_deg=surface_angle_deg,
        fluid_dn=fluid,
        top_dn=top,
        deep_dn=deep,
        band_px=_band_width_px(np.asarray(prof_d), np.asarray(prof_a), deep, top_px),
        profile_depth_px=np.asarray(prof_d, dtype=np.float64),
        profile_dn=np.asarray(prof_a, dtype=np.float64),
    )


def _band_width_px(depth: FloatArray, level: FloatArray, deep: float, top_px: float) -> float:
    """Full width at half maximum (px) of the activity peak near the surface above the
    deep-pile level; NaN when there is no peak of at least ``MIN_PEAK_DN``."""
    near = np.flatnonzero((depth >= -3.0) & (depth <= top_px + 3.0))
    if near.size == 0 or not math.isfinite(deep):
        return math.nan
    k = int(near[np.argmax(level[near])])
    height = float(level[k]) - deep
    if height < MIN_PEAK_DN:
        return math.nan
    half = deep + 0.5 * height
    lo = k
    while lo > 0 and level[lo - 1] >= half:
        lo -= 1
    hi = k
    while hi < level.size - 1 and level[hi + 1] >= half:
        hi += 1
    return float(depth[hi] - depth[lo]) + 1.0


def heat_map(
    av: Avalanche,
    theta_deg: NDArray[np.float64],
    t_from_s: float,
    drum_diameter_um: float,
    bead_diameter_um: float,
    window_s: float = 60.0,
    max_lag_s: float = 5.0,
    min_pairs: int = 3,
    top_beads: float = 3.0,
    deep_beads: float = 6.0,
    drums: Sequence[int] | None = None,
    pairs: Sequence[tuple[int, int]] | None = None,
) -> HeatMap:
    """Heat maps of one avalanche's drums from its stored frames.

    ``theta_deg`` (n, drums) the θ to use (quality-filtered, NaN elsewhere), degrees;
    ``t_from_s`` the window start (s since the tilt ended); ``drum_diameter_um`` and
    ``bead_diameter_um`` from the protocol, µm; ``drums`` which drums (0-based; all by
    default); ``pairs`` the frame pairs to use (e.g. a burst's, :func:`burst_pairs`) instead
    of those the window selects. Raises ``ValueError`` with fewer than two frames and
    :class:`~labctl.store.RunFileError` when a frame cannot be read.
    """
    if av.n_frames < 2:
        raise ValueError(f"{av.name}: a heat map needs at least two frames")
    if pairs is None:
        pairs = select_pairs(av.time_s, t_from_s, window_s, max_lag_s, min_pairs)
    if not pairs:
        raise ValueError(f"{av.name}: no frame pairs for a heat map")
    used = sorted({k for p in pairs for k in p})
    # Integer sums of grey levels and of squared differences are exact, so this equals the
    # sums in floating point; it is several times faster on full frames. Frames are decoded
    # a chunk at a time and dropped once no pair needs them.
    # 32-bit sums are exact up to 65 000 frames (255 · n) and 33 000 pairs (255² · n).
    wide = np.int64 if len(pairs) > 30_000 else np.int32
    total: NDArray[np.integer[Any]] | None = None
    diff_sq: NDArray[np.integer[Any]] | None = None
    cache: dict[int, NDArray[np.uint8]] = {}
    todo = sorted(pairs)
    for start in range(0, len(used), DECODE_CHUNK):
        chunk = _decode_all(av, used[start : start + DECODE_CHUNK])
        cache.update(chunk)
        for im in chunk.values():
            if total is None:
                total = np.zeros(im.shape, dtype=np.int64 if len(used) > 60_000 else np.int32)
            total += im
        ready = [p for p in todo if p[0] in cache and p[1] in cache]
        for i, j in ready:
            step = cache[j].astype(np.int16) - cache[i]
            if diff_sq is None:
                diff_sq = np.zeros(step.shape, dtype=wide)
            diff_sq += np.square(step, dtype=wide)
        todo = [p for p in todo if p not in ready]
        keep = min((p[0] for p in todo), default=math.inf)
        cache = {k: v for k, v in cache.items() if k >= keep}
    assert total is not None and diff_sq is not None
    diff_sq_mean = diff_sq / len(pairs)
    mean_frame = total / len(used)
    xs, ys, psi, score = locate_drums(mean_frame, av)
    radii = av.drum_geometry.radius_px
    bead_px = bead_diameter_um / (drum_diameter_um / (2.0 * float(np.mean(radii))))
    rows = np.asarray(used)
    which = range(av.drum_geometry.n_drums) if drums is None else drums
    maps = []
    for d in which:
        th = theta_deg[rows, d]
        th_mean = float(np.nanmean(th)) if np.any(np.isfinite(th)) else av.theta_start_deg
        angle = th_mean + float(av.roll_offset_deg[d])
        maps.append(
            drum_heat_map(
                d,
                diff_sq_mean,
                mean_frame,
                (float(xs[d]), float(ys[d])),
                float(radii[d]),
                angle,
                bead_px,
                top_beads,
                deep_beads,
            )
        )
    lags = np.array([av.time_s[j] - av.time_s[i] for i, j in pairs])
    return HeatMap(
        t_from_s=float(av.time_s[pairs[0][0]]),
        t_to_s=float(av.time_s[pairs[-1][1]]),
        n_pairs=len(pairs),
        lag_min_s=float(lags.min()),
        lag_max_s=float(lags.max()),
        bead_px=bead_px,
        top_band_px=top_beads * bead_px,
        deep_from_px=deep_beads * bead_px,
        rotation_deg=psi,
        registration_score=score,
        drums=tuple(maps),
        mean_frame=mean_frame,
    )
