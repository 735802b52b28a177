"""The pile's free surface in one drum: sub-pixel chord, robust line, θ, σ and a quality flag.

Method (per drum, on the drum's bounding box only)

1. *Coarse line.* The drum interior (inside 0.9 of the cavity radius) is block-reduced to
   about 40 px across and split in two classes by Otsu's threshold. The class boundary
   points are fitted by RANSAC + total least squares, which gives the chord's direction and
   offset to a few tenths of a degree and about a pixel. The pile is the class lying on the
   gravity side (image down) of that line; this is what makes inverted contrast work.
   Otsu's effectiveness η measures whether the interior holds two phases at all.
2. *Sub-pixel profile.* Along the chord's central ``window_fraction`` (70 % by default) the
   image is read column by column (row by row when |θ| > 45°, so the profile always crosses
   the surface at ≤ 45° from its normal). For each column, a band of half-width W around the
   predicted surface is read, with a level window on each side. The fluid and pile grey
   levels are fitted along the chord as straight lines (robustly), which removes
   illumination gradients; the band is normalised to the fluid fraction
   f = (I − I_pile)/(I_fluid − I_pile).
3. *Edge position per column.* The edge is a downward crossing of the level f = 0.7 (30 %
   of the way into the pile), interpolated linearly; of several crossings (a grain above
   the surface, a bright bead below it) the one with the largest local step wins. Once the
   blur is known (second pass) the crossing is read again against the column's own pile
   level, sampled just below the edge (:func:`_local_pile_level`): the bead texture
   touching the surface moves the crossing, and the pile a grain's width below carries
   most of the same offset. Edges blurred beyond σ = 1.75 px are fitted as a whole
   blurred step instead (:func:`_edge_fit`). The crossing sits on the fluid side of the
   step because the fluid is clear while the pile carries bead texture, which is what
   limits the precision; under a linear blur the iso-level is parallel to the surface, so
   its constant offset (≈ 0.5 σ of the blur) does not change θ. The partial-area position
   (band sum of f, linear in the surface profile, unbiased but more exposed to the
   texture) gives the chord's offset, which decides which columns form the central
   window, and its own angle as a cross-check.
4. *Line.* Theil–Sen start and Huber IRLS with a 4σ redescending cut find the outliers
   (grains, a bubble, rim pixels); the line is then the ordinary least-squares line of the
   points kept, because θ is the least-squares line of the surface itself and Huber
   weights would down-weight its real roughness. σθ is the slope's standard error from
   the residuals, inflated by their correlation length along the chord; it includes the
   surface roughness, so it is the scatter of the surface's own angle, not only of the
   measurement. The band is then re-centred on the line with a half-width set by the
   measured edge spread and the residuals, and steps 2–4 run once more.
   A drum whose edge is blurred beyond 1 px must reach σθ ≤ ``MAX_SIGMA_BLURRED_DEG`` to be
   ``ok`` (blurred grains above the surface give heavier tails than σ says).
5. *Is it a pile?* The step must be sharp (20–80 % width of the mean edge profile below
   max(2.5 px, 3 % of the radius, 2.5 × the rim edge width: a thin wall blurred by σ spans
   1.13 σ, a pile's blurred step 1.68 σ), each side uniform in depth (no depth bin's
   mean level off by more than 25 % of the contrast: a settling suspension shows clear
   fluid, haze and sediment), and the fluid not turbid (its pixel noise at most 1.6 × the
   PDMS noise + 1 grey level).

θ is the chord's angle to the image horizontal in degrees, positive when the surface rises
towards the right of the image (image y points down), before any camera-roll correction.

Quality flags: ``ok``; ``suspension`` (no two phases, no sharp step, a step too diffuse
to be a pile surface, a layered interior or turbid fluid — θ is ``None``);
``out_of_frame`` (part of the cavity is outside the image; θ is given when at least 40 %
of the central chord window is visible, else ``None``); ``poor_fit`` (too few inliers, σθ
above ``MAX_SIGMA_DEG``, or the two edge methods disagree beyond 1° and 6 times their
combined σ; θ given, not to be trusted).

Speed: :func:`measure_surfaces` measures all drums of a frame together, each stage on
padded arrays of every drum at once, so the cost per frame is a few Python-level steps
rather than a few per drum. Only the drums' regions are read (stacked as float32), and
what depends only on the drum positions (interior masks, pair and annulus sample
positions) is kept from one frame to the next while the drums stay put.

Assumptions where the spec is silent: gravity points down the image within ±45° (the roll
is small); the fluid side of the surface is clearer than the pile side; one chord per
drum (a flat pile surface, not a heap).

Why this module is long (about 1250 lines): the surface is measured for all drums of a frame
in one batch (one vectorised pass per stage, which is what makes a 6000 × 4000 frame take
milliseconds), so the coarse line, the profiles, the edge fit and the judgement share the
batch's padded arrays and plan. Split by stage, those private layouts would cross modules;
the stages are the numbered steps above.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labctl.estimate.drums import circle_in_frame
from labctl.estimate.fit import (
    correlation_factor_rows,
    fit_lines,
    ransac_lines_2d,
    robust_scale,
    row_median,
    row_robust_scale,
)
from labctl.estimate.image import FloatImage, Floats, check_image, grey_region
from labctl.quality import Quality

OK = Quality.OK
SUSPENSION = Quality.SUSPENSION
OUT_OF_FRAME = Quality.OUT_OF_FRAME
POOR_FIT = Quality.POOR_FIT
QUALITIES = (OK, SUSPENSION, OUT_OF_FRAME, POOR_FIT)

#: Fits with σθ above this are flagged ``poor_fit``, degrees.
MAX_SIGMA_DEG = 0.15
#: The same for a blurred edge (blur σ above 1 px): grains just above the surface become
#: bumps of its edge, whose errors have heavier tails than σ says, so a blurred drum must
#: be more precise to be called ``ok`` (measured: no ``ok`` error above 0.3° at blurs of
#: 0.6–5 px at 3000 px width with this limit, several with 0.15°).
MAX_SIGMA_BLURRED_DEG = 0.12
#: Otsu effectiveness below which the drum interior is not two phases (a single Gaussian
#: population gives 2/π ≈ 0.64).
MIN_TWO_PHASE_ETA = 0.72
#: A step smaller than this many robust noise σ of the fluid is no surface.
MIN_CONTRAST_SNR = 5.0
#: Calibration of σθ: the measured error spread over the modelled one, from the
#: adversarial scenes of the tests and the simulated micrographs (see ``benchmarks``).
SIGMA_SCALE = 1.2
#: Fluid-fraction level whose crossing marks the edge.
EDGE_LEVEL = 0.7


@dataclass(frozen=True)
class SurfaceFit:
    """What one drum's free surface measurement found.

    ``theta_image_deg`` (image angle, before roll correction) and ``sigma_deg`` are
    ``None`` when there is no usable surface. ``offset_px`` is the chord's signed distance
    from the drum centre along the downward normal (positive: the chord lies below the
    centre). ``contrast`` is fluid minus pile grey level, ``edge_width_px`` the 20–80 %
    width of the mean edge profile, ``residual_rms_px`` the weighted RMS of the edge points
    about the line, ``theta_area_deg`` the partial-area cross-check, ``reason`` a short
    explanation for any flag other than ``ok``.
    """

    theta_image_deg: float | None
    sigma_deg: float | None
    quality: Quality
    offset_px: float | None = None
    n_points: int = 0
    inlier_fraction: float = 0.0
    residual_rms_px: float = math.nan
    contrast: float = math.nan
    edge_width_px: float = math.nan
    two_phase_eta: float = math.nan
    theta_area_deg: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class DrumSpec:
    """One drum to measure with :func:`measure_surfaces`.

    ``center_px`` (x, y) and ``radius_px`` (cavity) in image pixels; ``rim_radius_px`` is
    the outer edge of the wall (``None``: a few per cent beyond the cavity);
    ``rim_edge_width_px`` the 20–80 % width of the rim edge in px (``None`` or NaN:
    unknown). The parameters mean what they mean for :func:`measure_surface`.
    """

    center_px: tuple[float, float]
    radius_px: float
    rim_radius_px: float | None = None
    rim_edge_width_px: float | None = None


@dataclass(frozen=True)
class _Line:
    theta: float  # rad, image convention (positive rises to the right)
    offset: float  # px along n = (sin θ, cos θ) from the centre


@dataclass(frozen=True)
class _Coarse:
    line: _Line
    eta: float


def _normal(theta: float) -> tuple[float, float]:
    return math.sin(theta), math.cos(theta)


def _tangent(theta: float) -> tuple[float, float]:
    return math.cos(theta), -math.sin(theta)


@dataclass(frozen=True)
class _Axes:
    """The profile frame: array index i across the surface (fluid at low i), j along it.

    ``col``: i = y, j = x (|θ| ≤ 45°). ``row_l``: i = x, j = y (θ > 45°, fluid on the
    left). ``row_r``: i = w − 1 − x, j = y (θ < −45°, fluid on the right).
    """

    mode: str
    w_roi: int

    @classmethod
    def for_angle(cls, theta: float, w_roi: int) -> _Axes:
        if abs(theta) <= math.pi / 4:
            return cls("col", w_roi)
        return cls("row_l" if theta > 0 else "row_r", w_roi)

    def view(self, roi: FloatImage) -> FloatImage:
        if self.mode == "col":
            return roi
        return roi.T if self.mode == "row_l" else roi.T[::-1, :]

    def to_a(self, x: float, y: float) -> tuple[float, float]:
        if self.mode == "col":
            return y, x
        return (x, y) if self.mode == "row_l" else ((self.w_roi - 1) - x, y)

    def from_a(self, i: float, j: float) -> tuple[float, float]:
        if self.mode == "col":
            return j, i
        return (i, j) if self.mode == "row_l" else ((self.w_roi - 1) - i, j)

    def line_from_a(self, a: float, b: float, cx: float, cy: float) -> _Line:
        """The line i = a + b·j as (θ, offset from the centre (cx, cy))."""
        x1, y1 = self.from_a(a, 0.0)
        x2, y2 = self.from_a(a + 100.0 * b, 100.0)
        dx, dy = x2 - x1, y2 - y1
        if dx < 0 or (dx == 0 and dy > 0):
            dx, dy = -dx, -dy
        theta = -math.atan2(dy, dx)
        if theta <= -math.pi / 2:
            theta += math.pi
        nx, ny = _normal(theta)
        return _Line(theta, (x1 - cx) * nx + (y1 - cy) * ny)


def _row_stat(a: Floats, need: NDArray[np.intp], *, median: bool) -> Floats:
    """Per-row median or mean over the finite values; NaN for rows with fewer than
    ``need`` (one count per row) finite values."""
    fin = np.isfinite(a)
    cnt = fin.sum(axis=1)
    if median:
        srt = np.sort(a, axis=1)  # NaN sorts last
        r = np.arange(a.shape[0])
        stat = 0.5 * (srt[r, (cnt - 1) // 2] + srt[r, cnt // 2])
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            stat = np.where(fin, a, 0.0).sum(axis=1) / cnt
    out: Floats = np.where(cnt >= need, stat, np.nan)
    return out


@dataclass(frozen=True)
class _Fine:
    line: _Line
    sigma: float  # rad
    n_points: int
    n_expected: int
    inlier_fraction: float
    rms: float
    contrast: float
    fluid_noise: float
    edge_width: float
    theta_area: float | None
    theta_area_sigma: float  # rad, from the area points' own scatter (roughness included)
    slope_abs: float
    fluid_level: float  # at mid-chord, grey levels
    pile_level: float


def _esf_width(x: list[float], f: list[float]) -> float:
    """20–80 % width of a falling edge profile, px, measured outward from its 50 % point.

    From the 50 % crossing nearest x = 0 the profile is followed up to where it first
    reaches 0.8 and down to where it first reaches 0.2, so texture far from the edge
    cannot widen it.
    """
    n = len(x)
    if n < 4:
        return math.nan
    falls = [i for i in range(n - 1) if f[i] >= 0.5 and not f[i + 1] >= 0.5]
    if not falls:
        return math.nan
    i50 = min(falls, key=lambda i: abs(x[i]))

    def interp(i: int, level: float) -> float:
        return x[i] + (f[i] - level) / (f[i] - f[i + 1]) * (x[i + 1] - x[i])

    i = i50
    while i > 0 and f[i] < 0.8:
        i -= 1
    if f[i] < 0.8:
        return math.nan
    x80 = interp(i, 0.8)
    j = i50 + 1
    while j < n - 1 and f[j] > 0.2:
        j += 1
    if f[j] > 0.2:
        return math.nan
    x20 = interp(j - 1, 0.2)
    return x20 - x80


@dataclass
class _Work:
    """One drum on its way through :func:`measure_surfaces`.

    Image coordinates (``cx``, ``cy``), the drum's region of interest (origin ``x0``,
    ``y0`` and size ``h`` × ``w`` in the image, clipped to it) and the centre in the
    region's coordinates (``lcx``, ``lcy``), all px; ``slot`` is the region's index in
    the stack of regions. The rest is what the stages found so far.
    """

    index: int
    cx: float
    cy: float
    r: float
    rim: float
    edge_ref: float | None
    in_frame: bool
    x0: int
    y0: int
    h: int
    w: int
    slot: int
    coarse: _Coarse | None = None
    line: _Line | None = None
    half_band: int = 0
    level_px: int = 0
    fine: _Fine | None = None
    blur_px: float = 0.0

    @property
    def lcx(self) -> float:
        return self.cx - self.x0

    @property
    def lcy(self) -> float:
        return self.cy - self.y0


# --- the geometry of a batch of drums, computed once per set of drum positions ----------

Ints = NDArray[np.intp]
Bools = NDArray[np.bool_]


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    """``a`` made read-only: a cached plan is shared by every later frame."""
    a.flags.writeable = False
    return a


def _pad(rows: list[NDArray[Any]], dtype: Any) -> tuple[NDArray[Any], Bools]:
    """Stack 1-D arrays of different lengths into (len(rows), longest), zero-padded, with a
    validity mask (both read-only)."""
    n = max([1] + [r.size for r in rows])
    out = np.zeros((len(rows), n), dtype=dtype)
    ok = np.zeros((len(rows), n), dtype=bool)
    for k, r in enumerate(rows):
        out[k, : r.size] = r
        ok[k, : r.size] = True
    return _frozen(out), _frozen(ok)


@dataclass(frozen=True)
class _CoarseGroup:
    """Drums whose interior is reduced by the same factor ``k`` for the coarse line.

    Per drum (rows): the reduced cells inside the interior circle (flat index into the
    slot's reduced grid), the pairs of horizontally and vertically adjacent cells among
    them (indices into the cell list, in the order of the boundary search) with the
    boundary point between them (ROI px), and the circle radius ``rho`` (px).
    """

    k: int
    members: Ints  # positions in the batch
    cells: Ints
    cell_ok: Bools
    pair_a: Ints
    pair_b: Ints
    pair_x: Floats
    pair_y: Floats
    pair_ok: Bools
    rho: Floats


@dataclass(frozen=True)
class _Plan:
    """Everything about a batch that depends only on where the drums are.

    Flat indices point into the stack of regions (slot offset included). ``few_cells``:
    the drum's interior has fewer than 30 reduced cells. Layering cells (``lay_*``): the
    sub-sampled interior inside 0.88 r, coordinates relative to the centre. PDMS
    (``pdms_*``): left pixels of horizontal neighbour pairs on an annulus beyond the rim.
    Fluid (``fluid_*``): left pixels of horizontal pairs inside 0.85 r, coordinates
    relative to the centre.
    """

    groups: tuple[_CoarseGroup, ...]
    few_cells: Bools
    lay_x: Floats
    lay_y: Floats
    lay_idx: Ints
    lay_ok: Bools
    pdms_idx: Ints
    pdms_ok: Bools
    fluid_x: Floats
    fluid_y: Floats
    fluid_idx: Ints
    fluid_ok: Bools


_DrumKey = tuple[float, float, float, float, int, int]  # lcx, lcy, r, rim (px), h, w


def _coarse_cells(
    lcx: float, lcy: float, r: float, h: int, w: int, k: int, w_red: int
) -> tuple[Ints, Ints, Ints, Floats, Floats, float]:
    """Interior cells of one drum's k-reduced region and its adjacent cell pairs."""
    hk, wk = h // k, w // k
    off = 0.5 * (k - 1)
    yy, xx = np.mgrid[0:hk, 0:wk]
    x = xx * k + off
    y = yy * k + off
    rho = 0.9 * r - 0.5 * k
    mask = (x - lcx) ** 2 + (y - lcy) ** 2 < rho * rho
    number = np.full(mask.shape, -1, dtype=np.intp)
    number[mask] = np.arange(int(mask.sum()))
    cells = (yy * w_red + xx)[mask]
    h_pair = mask[:, :-1] & mask[:, 1:]
    v_pair = mask[:-1, :] & mask[1:, :]
    pa = np.concatenate([number[:, :-1][h_pair], number[:-1, :][v_pair]])
    pb = np.concatenate([number[:, 1:][h_pair], number[1:, :][v_pair]])
    px = np.concatenate([(x[:, :-1][h_pair] + x[:, 1:][h_pair]) * 0.5, x[:-1, :][v_pair]])
    py = np.concatenate([y[:, :-1][h_pair], (y[:-1, :][v_pair] + y[1:, :][v_pair]) * 0.5])
    return cells, pa, pb, px.astype(np.float64), py.astype(np.float64), rho


@functools.lru_cache(maxsize=4)
def _plan(h_slot: int, w_slot: int, drums: tuple[_DrumKey, ...]) -> _Plan:
    """The geometry of a batch whose regions are stacked in (len(drums), h_slot, w_slot)."""
    size = h_slot * w_slot
    by_k: dict[int, list[int]] = {}
    few = np.zeros(len(drums), dtype=bool)
    coarse: list[tuple[Ints, Ints, Ints, Floats, Floats, float]] = []
    lay: list[tuple[Floats, Floats, Ints]] = []
    pdms: list[Ints] = []
    fluid: list[tuple[Floats, Floats, Ints]] = []
    for s, (lcx, lcy, r, rim, h, w) in enumerate(drums):
        k = max(1, round(r / 20.0))
        c = _coarse_cells(lcx, lcy, r, h, w, k, w_slot // k)
        coarse.append(c)
        few[s] = c[0].size < 30
        if not few[s]:
            by_k.setdefault(k, []).append(s)
        # Layering: the interior sub-sampled every kl px.
        kl = max(1, round(r / 32.0))
        sy, sx = np.mgrid[0 : -(-h // kl), 0 : -(-w // kl)]
        x = sx * kl - lcx
        y = sy * kl - lcy
        inside = x * x + y * y < (0.88 * r) ** 2
        lay.append((x[inside], y[inside], s * size + (sy * kl * w_slot + sx * kl)[inside]))
        # PDMS: horizontal neighbours on an annulus just outside the rim.
        width = max(3.0, 0.05 * r)
        n_ang = int(np.clip(2 * math.pi * rim, 64, 1024))
        ang = np.arange(n_ang) * (2 * math.pi / n_ang)
        rad = rim + 2.0 + np.arange(0.0, width, 1.5)
        px = np.rint(lcx + np.cos(ang)[:, None] * rad[None, :]).astype(np.intp).ravel()
        py = np.rint(lcy + np.sin(ang)[:, None] * rad[None, :]).astype(np.intp).ravel()
        ok = (px >= 0) & (px < w - 1) & (py >= 0) & (py < h)
        pdms.append(s * size + py[ok] * w_slot + px[ok])
        # Fluid noise: horizontal neighbours inside 0.85 r, every max(1, kl // 2) rows.
        ry = np.arange(0, h, max(1, kl // 2))
        rx = np.arange(w - 1)
        gx, gy = np.meshgrid(rx - lcx, ry - lcy)
        disc = gx * gx + gy * gy < (0.85 * r) ** 2
        iy, ix = np.meshgrid(ry, rx, indexing="ij")
        fluid.append((gx[disc], gy[disc], s * size + (iy * w_slot + ix)[disc]))
    groups = []
    for k, members in sorted(by_k.items()):
        parts = [coarse[s] for s in members]
        cells, cell_ok = _pad([p[0] for p in parts], np.intp)
        pair_a, pair_ok = _pad([p[1] for p in parts], np.intp)
        pair_b, _ = _pad([p[2] for p in parts], np.intp)
        pair_x, _ = _pad([p[3] for p in parts], np.float64)
        pair_y, _ = _pad([p[4] for p in parts], np.float64)
        groups.append(
            _CoarseGroup(
                k=k,
                members=_frozen(np.array(members, dtype=np.intp)),
                cells=cells,
                cell_ok=cell_ok,
                pair_a=pair_a,
                pair_b=pair_b,
                pair_x=pair_x,
                pair_y=pair_y,
                pair_ok=pair_ok,
                rho=_frozen(np.array([p[5] for p in parts])),
            )
        )
    lay_x, lay_ok = _pad([p[0] for p in lay], np.float64)
    lay_y, _ = _pad([p[1] for p in lay], np.float64)
    lay_idx, _ = _pad([p[2] for p in lay], np.intp)
    pdms_idx, pdms_ok = _pad(pdms, np.intp)
    fluid_x, fluid_ok = _pad([p[0] for p in fluid], np.float64)
    fluid_y, _ = _pad([p[1] for p in fluid], np.float64)
    fluid_idx, _ = _pad([p[2] for p in fluid], np.intp)
    return _Plan(
        groups=tuple(groups),
        few_cells=_frozen(few),
        lay_x=lay_x,
        lay_y=lay_y,
        lay_idx=lay_idx,
        lay_ok=lay_ok,
        pdms_idx=pdms_idx,
        pdms_ok=pdms_ok,
        fluid_x=fluid_x,
        fluid_y=fluid_y,
        fluid_idx=fluid_idx,
        fluid_ok=fluid_ok,
    )


# --- step 1: the coarse line, all drums at once ------------------------------------------

_PERCENTILES = np.array([0.5, 99.5]) / 100.0


def _otsu_rows(v: Floats, ok: Bools, bins: int = 128) -> tuple[Floats, Floats]:
    """:func:`labctl.estimate.image.otsu` of the ``ok`` values of every row: thresholds
    and effectiveness η, with the same percentile range and bin edges."""
    m = v.shape[0]
    rows = np.arange(m)
    cnt = ok.sum(axis=1)
    srt = np.sort(np.where(ok, v, np.inf), axis=1)
    last = np.maximum(cnt - 1, 0)
    ends = []
    for q in _PERCENTILES:
        vi = (cnt - 1) * q
        prev = np.floor(vi)
        top = vi >= cnt - 1
        i0 = np.where(top, last, prev).astype(np.intp)
        i1 = np.where(top, last, prev + 1).astype(np.intp)
        a, b = srt[rows, i0], srt[rows, np.minimum(i1, last)]
        gamma = vi - prev
        diff = b - a
        ends.append(np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma))
    lo, hi = ends
    spread = hi > lo
    hi_safe = np.where(spread, hi, lo + 1.0)
    vc = np.where(ok, np.clip(v, lo[:, None], hi_safe[:, None]), lo[:, None])
    edges = np.linspace(lo, hi_safe, bins + 1, axis=1)
    idx = (((vc - lo[:, None]) / (hi_safe - lo)[:, None]) * bins).astype(np.intp)
    idx[idx == bins] -= 1
    idx -= vc < np.take_along_axis(edges, idx, axis=1)
    idx += (vc >= np.take_along_axis(edges, idx + 1, axis=1)) & (idx != bins - 1)
    hist = np.bincount((rows[:, None] * bins + idx)[ok], minlength=m * bins).reshape(m, bins)
    p = hist.astype(np.float64) / np.maximum(hist.sum(axis=1), 1)[:, None]
    centres = 0.5 * (edges[:, :-1] + edges[:, 1:])
    w0 = np.cumsum(p, axis=1)
    mu = np.cumsum(p * centres, axis=1)
    mt = mu[:, -1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - mu) ** 2 / (w0 * (1.0 - w0))
    between[~np.isfinite(between)] = 0.0
    k = np.argmax(between[:, :-1], axis=1)
    var = np.sum(p * (centres - mt) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = np.where(var > 0, between[rows, k] / var, 0.0)
    t = edges[rows, k + 1]
    return np.where(spread, t, lo), np.where(spread, eta, 0.0)


def _block_mean(stack: FloatImage, k: int, exact32: bool) -> FloatImage:
    """Block means of k × k pixels of every region in ``stack`` (as :func:`reduce` does).

    The sums run over the block's rows, then its columns, in float64 as in :func:`reduce`,
    or in float32 when ``exact32`` says the pixels are integers small enough for float32
    sums to be exact (the same numbers, faster).
    """
    h, w = stack.shape[1], stack.shape[2]
    hk, wk = h // k, w // k
    a = stack[:, : hk * k, : wk * k]
    rows: NDArray[np.floating[Any]] = a[:, 0::k, :].astype(np.float32 if exact32 else np.float64)
    for i in range(1, k):
        rows += a[:, i::k, :]
    sums = rows[:, :, 0::k].copy()
    for j in range(1, k):
        sums += rows[:, :, j::k]
    out: FloatImage = sums.astype(np.float32) / np.float32(k * k)
    return out


def _coarse_all(
    stack: FloatImage, plan: _Plan, work: list[_Work], exact32: bool
) -> dict[int, _Coarse | tuple[Quality, str, float]]:
    """Step 1 for every drum of the batch: coarse line, or (quality, reason, η).

    ``exact32``: the regions hold integers of at most 16 bits (see :func:`_block_mean`).
    """
    out: dict[int, _Coarse | tuple[Quality, str, float]] = {}
    for few in np.flatnonzero(plan.few_cells):
        out[int(few)] = (POOR_FIT, "too little of the drum interior is visible", math.nan)
    for g in plan.groups:
        whole = g.members.size == stack.shape[0]  # one group: no copy of the stack
        red = _block_mean(stack if whole else stack[g.members], g.k, exact32)
        n = g.members.size
        rows = np.arange(n)[:, None]
        rv = red.reshape(n, -1)[rows, g.cells]
        t, eta = _otsu_rows(rv.astype(np.float64), g.cell_ok)
        cls = rv > t.astype(np.float32)[:, None]
        edge = g.pair_ok & (cls[rows, g.pair_a] != cls[rows, g.pair_b])
        n_b = edge.sum(axis=1)
        order = np.argsort(~edge, axis=1, kind="stable")
        width = max(1, int(n_b.max()))
        bx = g.pair_x[rows, order][:, :width]
        by = g.pair_y[rows, order][:, :width]
        two_phase = eta >= MIN_TWO_PHASE_ETA
        todo = np.flatnonzero(two_phase & (n_b >= 6))
        fit = ransac_lines_2d(bx[todo], by[todo], n_b[todo], 1.2 * g.k)
        for row in range(n):
            s = int(g.members[row])
            e = float(eta[row])
            if not two_phase[row]:
                out[s] = (SUSPENSION, f"interior is not two phases (Otsu η = {e:.2f})", e)
            elif n_b[row] < 6:
                out[s] = (SUSPENSION, "no phase boundary inside the drum", e)
        for j, at in enumerate(todo):
            s = int(g.members[at])
            e = float(eta[at])
            rho = float(g.rho[at])
            if not fit.ok[j] or int(fit.inliers[j].sum()) < max(5, int(0.3 * rho / g.k)):
                out[s] = (SUSPENSION, "the phase boundary is not a straight chord", e)
                continue
            theta = -math.atan2(float(fit.direction[j, 1]), float(fit.direction[j, 0]))
            if theta <= -math.pi / 2:
                theta += math.pi
            elif theta > math.pi / 2:
                theta -= math.pi
            nx, ny = _normal(theta)
            wk = work[s]
            d = (float(fit.centre[j, 0]) - wk.lcx) * nx + (float(fit.centre[j, 1]) - wk.lcy) * ny
            # Gravity side: the class with the larger mean coordinate along n is the pile.
            # The fine stage reads which side is which from the levels, so only the
            # geometry is returned.
            out[s] = _Coarse(_Line(theta, d), e)
    return out


# --- steps 2–4: sub-pixel chord and line, all drums at once --------------------------------


@dataclass(frozen=True)
class _Chord:
    """One drum's chord window in its profile frame (see :class:`_Axes`)."""

    work: _Work
    axes: _Axes
    a: float  # predicted surface i = a + b·j
    b: float
    c0: int  # first profile column j
    n_cols: int
    n_expected: int
    ci: float  # drum centre (i, j)
    cj: float
    view_h: int  # rows of the profile view


def _chord(wk: _Work, window_fraction: float) -> _Chord | tuple[Quality, str]:
    """Where the chord's central window lies, or why it cannot be measured."""
    assert wk.line is not None
    cx, cy, r = wk.lcx, wk.lcy, wk.r
    theta, d = wk.line.theta, wk.line.offset
    if abs(d) > 0.92 * r:
        return (POOR_FIT, "chord too close to the rim")
    hc = math.sqrt(r * r - d * d)
    nx, ny = _normal(theta)
    tx, ty = _tangent(theta)
    fx, fy = cx + d * nx, cy + d * ny
    half_w = window_fraction * hc
    axes = _Axes.for_angle(theta, wk.w)
    to_a = axes.to_a
    i1, j1 = to_a(fx - half_w * tx, fy - half_w * ty)
    i2, j2 = to_a(fx + half_w * tx, fy + half_w * ty)
    ci, cj = to_a(cx, cy)
    if abs(j2 - j1) < 1e-9:
        return (POOR_FIT, "degenerate chord")
    b = (i2 - i1) / (j2 - j1)
    a = i1 - b * j1
    j_lo, j_hi = min(j1, j2), max(j1, j2)
    n_expected = int(math.floor(j_hi) - math.ceil(j_lo) + 1)
    view_h, view_w = (wk.h, wk.w) if axes.mode == "col" else (wk.w, wk.h)
    c0 = max(0, math.ceil(j_lo))
    n_cols = min(view_w - 1, math.floor(j_hi)) + 1 - c0
    if n_cols < 6:
        return (OUT_OF_FRAME, "the chord is not in the frame")
    return _Chord(wk, axes, a, b, c0, n_cols, n_expected, ci, cj, view_h)


def _profile_steps(ch: _Chord, h_slot: int, w_slot: int) -> tuple[int, int, int]:
    """(step of i, step of j, index of (0, 0)) of the profile view in the flat stack."""
    base = ch.work.slot * h_slot * w_slot
    if ch.axes.mode == "col":  # i = y, j = x
        return w_slot, 1, base
    if ch.axes.mode == "row_l":  # i = x, j = y
        return 1, w_slot, base
    return -1, w_slot, base + ch.work.w - 1  # i = w − 1 − x, j = y


def _fine_all(
    stack: FloatImage, work: list[_Work], window_fraction: float
) -> dict[int, _Fine | tuple[Quality, str]]:
    """Steps 2–4 for every drum in ``work`` (each at its current line, half band and level
    width), by slot: the sub-pixel chord, or (quality, reason)."""
    out: dict[int, _Fine | tuple[Quality, str]] = {}
    chords: list[_Chord] = []
    for wk in work:
        ch = _chord(wk, window_fraction)
        if isinstance(ch, _Chord):
            chords.append(ch)
        else:
            out[wk.slot] = ch
    if not chords:
        return out
    with np.errstate(all="ignore"):
        _profiles(stack, chords, out)
    return out


#: 20–80 % width of a Gaussian-blurred step per σ of the blur.
_WIDTH_PER_SIGMA = 1.683
#: Offset of the EDGE_LEVEL crossing from a blurred step's 50 % point, in σ of the blur.
_LEVEL_Z = 0.5244  # Φ⁻¹(0.7)
#: Shift of the EDGE_LEVEL crossing of a blurred step per σ of the blur when the pile's
#: level moves by t of the contrast, per t: (1 − level)/φ(Φ⁻¹(level)).
_CROSS_TEXTURE = (1.0 - EDGE_LEVEL) / (math.exp(-0.5 * _LEVEL_Z**2) / math.sqrt(2.0 * math.pi))
#: Blur (σ, px) from which the edges are fitted with the whole blurred profile.
_FIT_BLUR_PX = 1.75


def _erf(x: Floats) -> Floats:
    """erf, vectorised (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7)."""
    t = 1.0 / (1.0 + 0.3275911 * np.abs(x))
    poly = t * (
        0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))
    )
    out: Floats = np.sign(x) * (1.0 - poly * np.exp(-x * x))
    return out


def _edge_fit(
    s_iso: Floats, f: Floats, pos: Floats, blur: Floats, pile_t: Floats
) -> tuple[Floats, Floats, Floats]:
    """Edge positions from the whole blurred step, and each column's position variance.

    The level crossing uses two pixels per column; a defocused edge spreads its
    information over several σ, so there (σ at least ``_FIT_BLUR_PX``) the column's fluid
    fraction is fitted with the blurred step f(i) = ½ erfc((i − s)/(√2 σ)) by Gauss–Newton
    from the crossing (two steps, each at most σ), every pixel weighted by how much the
    step moves it; the result is returned on the crossing's scale (s − 0.524 σ), so both
    kinds of edge mean the same line. Sharper drums keep the crossing.

    The variance of each column's position, Σ g² r² / (Σ g²)² with g the step's
    sensitivity to s and r the residuals of the fluid fraction about the fitted step
    (σ at least 0.5 px), is the measurement's own: the pixel noise and the texture where
    the edge is, not the surface's roughness, which moves the step without leaving
    residuals. The third result is each column's remaining Gauss–Newton step, the
    measurement error's own sample, whose correlation along the chord the caller needs.
    """
    out = s_iso.copy()
    var = np.full(s_iso.shape, np.nan)
    err = np.full(s_iso.shape, np.nan)
    for k in range(s_iso.shape[0]):
        sig = max(0.5, float(blur[k]))
        fit = float(blur[k]) >= _FIT_BLUR_PX
        s50 = s_iso[k] + _LEVEL_Z * sig
        fk, pk = f[k], pos[k]
        ok = np.isfinite(fk)
        for it in range(3 if fit else 1):
            z = (pk - s50[:, None]) / sig
            model = 0.5 * (1.0 - _erf(z / math.sqrt(2.0)))
            if not fit:  # the step between the fluid and the column's own pile level
                tk = pile_t[k][:, None]
                model = tk + (1.0 - tk) * model
            g = np.where(ok, np.exp(-0.5 * z * z) / (sig * math.sqrt(2.0 * math.pi)), 0.0)
            r = np.where(ok, fk - model, 0.0)
            den = (g * g).sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                var[k] = (g * g * r * r).sum(axis=1) / (den * den)
                err[k] = (g * r).sum(axis=1) / den
                if fit and it < 2:
                    s50 = s50 + np.clip(err[k], -sig, sig)
        if fit:
            out[k] = s50 - _LEVEL_Z * sig
    return out, var, err


#: Depth below the edge, in σ of the blur (at least 1.5 px), where a column's own pile level
#: is read for :func:`_local_pile_level`.
LOCAL_PILE_DEPTH_SIGMA = 1.5
LOCAL_PILE_DEPTH_MIN_PX = 1.5
#: The texture's correlation at the sample's depth, estimated along the chord from the
#: level window (a mean over rows, lowered by the noise), understates the correlation over
#: the pixel or two to the edge: the sample is trusted fully once this estimate exceeds
#: 1 / LOCAL_PILE_TRUST, proportionally less below (measured on the adversarial scenes:
#: 3 px grains corrected fully, 0.8 px grains hardly at all).
LOCAL_PILE_TRUST = 2.0


def _local_pile_level(
    s_iso: Floats,
    f: Floats,
    k_best: Ints,
    base: Ints,
    wb: Ints,
    blur: Floats,
    rho1: Floats,
    share: Floats,
) -> tuple[Floats, Floats]:
    """Edge crossings re-read against each column's own pile level.

    The bead texture touching the surface moves a column's crossing: a brighter pile
    there raises the step's foot, and the EDGE_LEVEL crossing slides into the pile by
    (1 − level)·t over the step's slope. The texture is correlated over a grain, so the
    pile a little below the edge (``LOCAL_PILE_DEPTH_SIGMA`` σ of the blur beyond the
    crossing, at least 1.5 px, two samples 1 px apart) carries most of the same offset t:
    the column's crossing is taken at level + (1 − level)·t instead, the crossing of the
    profile normalised to its own pile level. t is the sample's offset (less the step's own
    tail there) shrunk to its best linear prediction of the texture at the edge: times the
    texture's correlation at that depth (``rho1``, its lag-1 correlation along the chord,
    per drum, to the power of the depth; see ``LOCAL_PILE_TRUST``), and times its
    ``share`` of the sample's variance against the pixel noise; fine-grained texture (no
    correlation at that depth) leaves the crossing where it is. Columns whose sample falls
    outside the band, or with no crossing of the new level next to the old one, keep
    their crossing.
    Edges fitted as a whole blurred step (blur ≥ ``_FIT_BLUR_PX``), and every edge on the
    first pass, before the blur is known (0), are left as they are. Returns the crossings
    and each column's pile offset t used (0 where none was).
    """
    n, m, n_band = f.shape
    di, ci = np.arange(n)[:, None], np.arange(m)[None, :]
    depth = np.maximum(LOCAL_PILE_DEPTH_MIN_PX, LOCAL_PILE_DEPTH_SIGMA * blur)[:, None]
    # Position in band samples: sample k is at base − wb + k.
    u0 = s_iso - (base - wb[:, None]) + depth
    samples = []
    for extra in (0.0, 1.0):
        u = u0 + extra
        ok = np.isfinite(u) & (u >= 0.0) & (u <= n_band - 1.0)
        k0 = np.clip(np.floor(np.where(ok, u, 0.0)).astype(np.intp), 0, n_band - 2)
        w = np.where(ok, u, 0.0) - k0
        v = (1.0 - w) * f[di, ci, k0] + w * f[di, ci, k0 + 1]
        samples.append(np.where(ok, v, np.nan))
    # Less the blurred step's own tail at those depths (from its 50 % point, which lies
    # 0.524 σ beyond the crossing), so that only the pile's offset remains.
    sig = np.maximum(blur, 0.3)[:, None]
    tail = sum(
        0.5 * (1.0 - _erf((depth + extra - _LEVEL_Z * sig) / (math.sqrt(2.0) * sig)))
        for extra in (0.0, 1.0)
    )
    gain = np.minimum(LOCAL_PILE_TRUST * rho1[:, None] ** (depth + 0.5), 1.0) * share[:, None]
    t = np.clip(gain * 0.5 * (samples[0] + samples[1] - tail), -0.5, 0.5)
    level = EDGE_LEVEL + (1.0 - EDGE_LEVEL) * t
    # Crossings of each column's own level; the one nearest the first crossing wins.
    lv = level[:, :, None]
    cross = (f[:, :, :-1] >= lv) & (f[:, :, 1:] < lv)
    kk = np.arange(n_band - 1)[None, None, :]
    dist = np.where(cross, np.abs(kk - k_best[:, :, None]), n_band)
    k2 = np.argmin(dist, axis=2)
    found = (dist[di, ci, k2] <= 2) & np.isfinite(level)
    f0, f1 = f[di, ci, k2], f[di, ci, k2 + 1]
    frac = np.where(f0 != f1, (f0 - level) / (f0 - f1), 0.5)
    s_new = base - wb[:, None] + k2 + frac
    use = found & np.isfinite(s_iso) & ((blur > 0.0) & (blur < _FIT_BLUR_PX))[:, None]
    out: Floats = np.where(use, s_new, s_iso)
    t_used: Floats = np.where(use, t, 0.0)
    return out, t_used


def _profiles(
    stack: FloatImage, chords: list[_Chord], out: dict[int, _Fine | tuple[Quality, str]]
) -> None:
    """Read, normalise and fit the surface profiles of ``chords`` (results into ``out``)."""
    n = len(chords)
    h_slot, w_slot = stack.shape[1], stack.shape[2]
    flat = stack.reshape(-1)
    a = np.array([c.a for c in chords])
    b = np.array([c.b for c in chords])
    c0 = np.array([c.c0 for c in chords])
    n_cols = np.array([c.n_cols for c in chords])
    ci = np.array([c.ci for c in chords])[:, None, None]
    cj = np.array([c.cj for c in chords])[:, None, None]
    view_h = np.array([c.view_h for c in chords])[:, None, None]
    wb = np.array([c.work.half_band for c in chords])
    lw = np.array([c.work.level_px for c in chords])
    r_in = np.array([c.work.r - max(1.5, 0.03 * c.work.r) for c in chords])
    # Profile pixel (i, j) of a drum is stack element origin + i·step_i + j·step_j.
    step_i, step_j, origin = np.array([_profile_steps(c, h_slot, w_slot) for c in chords]).T
    # The band of half-width wb around the predicted surface, with a level window of lw
    # on each side, for every column of the chord window: (drum, column, offset).
    jj = np.arange(int(n_cols.max()))
    cols = c0[:, None] + jj[None, :]
    col_ok = jj[None, :] < n_cols[:, None]
    colf = np.where(col_ok, cols, np.nan)
    ic = a[:, None] + b[:, None] * cols
    base = np.rint(ic).astype(np.intp)
    n_lw, n_band = int(lw.max()), int((2 * wb + 1).max())
    p, q = np.arange(n_lw)[None, :], np.arange(n_band)[None, :]
    offs = np.concatenate([(-wb - lw)[:, None] + p, -wb[:, None] + q, (wb + 1)[:, None] + p], 1)
    off_ok = np.concatenate([p < lw[:, None], q < (2 * wb + 1)[:, None], p < lw[:, None]], 1)
    rows = base[:, :, None] + offs[:, None, :]
    inside = (rows >= 0) & (rows < view_h) & off_ok[:, None, :] & col_ok[:, :, None]
    inside &= (rows - ci) ** 2 + (cols[:, :, None] - cj) ** 2 < (r_in * r_in)[:, None, None]
    idx = (origin[:, None] + cols * step_j[:, None])[:, :, None] + rows * step_i[:, None, None]
    vals = np.where(inside, flat[np.where(inside, idx, 0)], np.nan).astype(np.float64)
    fl = vals[:, :, :n_lw]
    band = vals[:, :, n_lw : n_lw + n_band]
    pl = vals[:, :, n_lw + n_band :]
    m = jj.size
    need = np.repeat(np.maximum(1, lw // 2), m)
    fluid_col = _row_stat(fl.reshape(n * m, n_lw), need, median=True).reshape(n, m)
    pile_col = _row_stat(pl.reshape(n * m, n_lw), need, median=False).reshape(n, m)
    lev = fit_lines(np.concatenate([colf, colf]), np.concatenate([fluid_col, pile_col]))
    i_f = lev.a[:n, None] + lev.b[:n, None] * colf
    i_p = lev.a[n:, None] + lev.b[n:, None] * colf
    delta = i_f - i_p
    contrast = row_median(delta, col_ok)
    dfl = (fl[:, :, 1:] - fl[:, :, :-1]).reshape(n, -1)
    dfl_ok = np.isfinite(dfl)
    fluid_noise = np.where(
        dfl_ok.sum(axis=1) >= 8, row_robust_scale(dfl, dfl_ok, floor=0.35) / math.sqrt(2.0), np.nan
    )
    for short in np.flatnonzero(~np.isfinite(fluid_noise)):  # too few neighbour pairs
        rest = (fl[short] - fluid_col[short][:, None])[np.isfinite(fl[short])].ravel()
        fluid_noise[short] = robust_scale(rest, floor=0.25)
    # Fluid fraction in the band and its downward crossings of EDGE_LEVEL. A grain in the
    # fluid or a bright grain in the pile makes extra crossings; the surface is the
    # crossing with the largest local step (mean fluid fraction over 3 samples above it
    # minus 3 below), ties going to the one nearest the predicted line.
    f = (band - i_p[:, :, None]) / delta[:, :, None]
    boffs = (-wb[:, None] + q).astype(np.float64)
    ok_f = np.isfinite(f)
    cross = (f[:, :, :-1] >= EDGE_LEVEL) & (f[:, :, 1:] < EDGE_LEVEL)
    has = cross.any(axis=2) & (f[:, :, 0] >= EDGE_LEVEL)
    fz = np.where(ok_f, f, 0.0)
    zero = np.zeros((n, m, 1))
    cs = np.concatenate([zero, np.cumsum(fz, axis=2)], axis=2)
    cn = np.concatenate([zero, np.cumsum(ok_f, axis=2)], axis=2)
    kk = np.arange(n_band - 1)
    lo_a, hi_b = np.maximum(kk - 2, 0), np.minimum(kk + 4, n_band)
    cs_k, cn_k = cs[:, :, 1:n_band], cn[:, :, 1:n_band]  # at kk + 1
    above = (cs_k - cs[:, :, lo_a]) / (cn_k - cn[:, :, lo_a])
    below = (cs[:, :, hi_b] - cs_k) / (cn[:, :, hi_b] - cn_k)
    pred_off = (ic - base)[:, :, None] - boffs[:, None, :-1]
    score = np.where(cross, above - below - 0.02 * np.abs(pred_off), -np.inf)
    score[~np.isfinite(score)] = -np.inf
    k_best = np.argmax(score, axis=2)
    di, ci_ = np.arange(n)[:, None], np.arange(m)[None, :]
    has &= np.isfinite(score[di, ci_, k_best])
    f0, f1 = f[di, ci_, k_best], f[di, ci_, k_best + 1]
    frac = np.where(f0 != f1, (f0 - EDGE_LEVEL) / (f0 - f1), 0.5)
    s_iso = np.where(has, base + boffs[di, k_best] + frac, np.nan)
    blur = np.array([c.work.blur_px for c in chords])
    # How much of a pile sample below the edge to trust as the edge's own texture: the
    # texture's correlation at that depth (from its lag-1 correlation along the chord)
    # times its share against the noise.
    dev = pile_col - i_p
    dev_ok = np.isfinite(dev)
    with np.errstate(invalid="ignore", divide="ignore"):
        tex = row_robust_scale(dev / delta, dev_ok & np.isfinite(delta), floor=0.0)
        dz = np.where(dev_ok, dev - row_median(dev, dev_ok)[:, None], 0.0)
        rho1 = (dz[:, 1:] * dz[:, :-1]).sum(axis=1) / (dz * dz).sum(axis=1)
        noise_f = fluid_noise / np.abs(contrast)
        share = tex**2 / (tex**2 + 0.5 * noise_f**2)
    rho1 = np.where(np.isfinite(rho1), np.clip(rho1, 0.0, 0.99), 0.0)
    share = np.where(np.isfinite(share), share, 0.0)
    s_iso, pile_t = _local_pile_level(s_iso, f, k_best, base, wb, blur, rho1, share)
    s_iso, s_var, s_err = _edge_fit(s_iso, f, base[:, :, None] + boffs[:, None, :], blur, pile_t)
    # Partial area: linear in the surface profile.
    band_ok = np.isfinite(band).sum(axis=2) == (2 * wb + 1)[:, None]
    s_area = np.where(band_ok, base - wb[:, None] - 0.5 + fz.sum(axis=2), np.nan)
    srf = fit_lines(np.concatenate([colf, colf]), np.concatenate([s_iso, s_area]))
    a_iso, b_iso = srf.a[:n], srf.b[:n]
    # Edge spread: mean fluid fraction against the distance from each column's own edge
    # (so the surface roughness does not widen it); columns without an edge use the line.
    # Bins of 0.5 px from −wb − 0.5 to wb + 0.5, the last one closed.
    ref = np.where(np.isfinite(s_iso), s_iso, a_iso[:, None] + b_iso[:, None] * colf)
    rel2 = 2.0 * ((base[:, :, None] + boffs[:, None, :]) - ref[:, :, None])
    n_bins = 4 * wb + 2
    bin_f = np.floor(rel2) + (2 * wb + 1)[:, None, None]
    bin_f = np.where(rel2 == (2 * wb + 1)[:, None, None], n_bins[:, None, None] - 1, bin_f)
    use = ok_f & (bin_f >= 0) & (bin_f < n_bins[:, None, None])
    nb = int(n_bins.max())
    key = (np.arange(n)[:, None, None] * nb + bin_f)[use].astype(np.intp)
    h_sum = np.bincount(key, weights=f[use], minlength=n * nb).reshape(n, nb)
    h_cnt = np.bincount(key, minlength=n * nb).reshape(n, nb)
    h_ok = h_cnt > 0
    esf = h_sum / np.maximum(h_cnt, 1)
    centres = (-wb - 0.25)[:, None] + 0.5 * np.arange(nb)[None, :]
    n_pts = np.isfinite(s_iso).sum(axis=1)
    # The level crossing sits a fraction of the blur above the surface; the partial area is
    # unbiased. The chord keeps the crossing's slope and takes its position from the area
    # estimate (the position sets which columns form the central window).
    kept = (srf.weights[:n] > 0) & np.isfinite(s_area)
    shift = s_area - (a_iso[:, None] + b_iso[:, None] * colf)
    med = row_median(shift, kept)
    close = kept & (
        np.abs(shift - med[:, None]) <= 3.0 * row_robust_scale(shift, kept, floor=0.05)[:, None]
    )
    moved = np.where(close, shift, 0.0).sum(axis=1) / np.maximum(close.sum(axis=1), 1)
    intercept = np.where(kept.sum(axis=1) >= 6, a_iso + moved, a_iso)
    # σθ from the columns' own measurement variances (not the roughness, which is part of
    # the surface whose line θ is): a least-squares slope's variance, inflated by the
    # correlation of the columns' errors along the chord (texture seen through the blur).
    use_v = (srf.weights[:n] > 0) & np.isfinite(s_var) & np.isfinite(s_err) & np.isfinite(colf)
    n_v = np.maximum(use_v.sum(axis=1), 1)
    x_m = np.where(use_v, colf, 0.0).sum(axis=1) / n_v
    xc2 = np.where(use_v, (colf - x_m[:, None]) ** 2, 0.0)
    # The errors' correlation length is the texture's where the edge is: measured on the
    # pile's own level beside the band (its deviations from the fitted level line along
    # the chord), which the roughness does not touch.
    corr = correlation_factor_rows(np.where(dev_ok, dev, 0.0), dev_ok.astype(np.float64), 24)
    # A fitted blurred step absorbs the texture beside it into its position, leaving no
    # residual: a pile-side offset t (in fluid-fraction units) moves it by t·√π·σ. So the
    # texture's spread beside the band adds (σ_t √π σ)² to every column of such a drum.
    # A level crossing moves by (1 − level)/φ(z)·σ·t for the same offset; within about a
    # pixel of a sharp edge the texture still shows in the column's own residuals, so only
    # the blur beyond 1 px (in quadrature) hides it.
    absorb2 = np.where(
        blur >= _FIT_BLUR_PX,
        math.pi * blur**2,
        _CROSS_TEXTURE**2 * np.maximum(blur**2 - 1.0, 0.0),
    )
    s_var = s_var + (tex**2 * absorb2)[:, None]
    slope_var = (xc2 * np.where(use_v, s_var, 0.0)).sum(axis=1) * corr / xc2.sum(axis=1) ** 2
    slope_sigma = SIGMA_SCALE * np.sqrt(slope_var)
    col_mid = c0 + 0.5 * (n_cols - 1)
    fluid_level = lev.a[:n] + lev.b[:n] * col_mid
    pile_level = lev.a[n:] + lev.b[n:] * col_mid
    for k, ch in enumerate(chords):
        wk = ch.work
        if not (lev.ok[k] and lev.ok[n + k]):
            out[wk.slot] = (POOR_FIT, "fluid or pile level not measurable beside the surface")
            continue
        c = float(contrast[k])
        if abs(c) < MIN_CONTRAST_SNR * float(fluid_noise[k]):
            out[wk.slot] = (SUSPENSION, f"no step at the surface (contrast {c:.1f} grey levels)")
            continue
        if not srf.ok[k]:
            out[wk.slot] = (POOR_FIT, "too few surface points")
            continue
        sel = h_ok[k]
        edge_width = _esf_width(centres[k][sel].tolist(), esf[k][sel].tolist())
        bk = float(b_iso[k])
        line_out = ch.axes.line_from_a(float(intercept[k]), bk, wk.lcx, wk.lcy)
        theta_area = (
            ch.axes.line_from_a(float(srf.a[n + k]), float(srf.b[n + k]), wk.lcx, wk.lcy).theta
            if srf.ok[n + k]
            else None
        )
        out[wk.slot] = _Fine(
            line=line_out,
            sigma=float(slope_sigma[k]) / (1.0 + bk * bk),
            n_points=int(n_pts[k]),
            n_expected=max(ch.n_expected, 1),
            inlier_fraction=float(srf.inlier_fraction[k]),
            rms=float(srf.rms_px[k]),
            contrast=c,
            fluid_noise=float(fluid_noise[k]),
            edge_width=edge_width,
            theta_area=theta_area,
            theta_area_sigma=float(srf.slope_sigma[n + k]) / (1.0 + float(srf.b[n + k]) ** 2),
            slope_abs=abs(bk),
            fluid_level=float(fluid_level[k]),
            pile_level=float(pile_level[k]),
        )


# --- step 5: is it a pile? -------------------------------------------------------------------


@dataclass(frozen=True)
class _Layering:
    fluid_mismatch: float  # |far − near| / contrast on the fluid side
    pile_mismatch: float
    pdms_noise: float  # grey levels, from adjacent-pixel differences outside the rim
    fluid_noise: float  # the same in the fluid far above the surface (NaN if too little)


def _layering_all(
    stack: FloatImage, plan: _Plan, items: list[tuple[_Work, float]]
) -> list[_Layering]:
    """Are the phases uniform away from the surface, and how noisy is the PDMS?

    For each (drum, gap px): a real pile is one phase from its surface to the wall and the
    fluid above is one phase too; a settling suspension shows a clear layer, a haze and a
    sediment, so on one side the mean level in some depth bin (bins of 8 % of the radius
    from ``gap`` beyond the surface to the wall, at least 12 pixels) differs from the level
    beside the detected step. The PDMS noise comes from horizontal neighbours on an
    annulus just outside the rim, the fluid noise from those in the fluid farther than
    max(gap + 2 px, 0.2 r) above the surface (at least 40 pairs).
    """
    n = len(items)
    flat = stack.reshape(-1)
    slots: Ints | slice = np.array([wk.slot for wk, _ in items])
    if n == plan.few_cells.size and bool(np.all(slots == np.arange(n))):
        slots = slice(None)  # every drum of the batch, in order: no copies of the plan
    fines = [wk.fine for wk, _ in items]
    assert all(f is not None for f in fines)
    lines = [f.line for f in fines if f is not None]
    nx = np.array([math.sin(ln.theta) for ln in lines])[:, None]
    ny = np.array([math.cos(ln.theta) for ln in lines])[:, None]
    off = np.array([ln.offset for ln in lines])[:, None]
    gap = np.array([g for _, g in items])[:, None]
    r = np.array([wk.r for wk, _ in items])[:, None]
    level_f = np.array([f.fluid_level for f in fines if f is not None])[:, None]
    level_p = np.array([f.pile_level for f in fines if f is not None])[:, None]
    delta = np.abs(level_f - level_p)
    v = plan.lay_x[slots] * nx + plan.lay_y[slots] * ny - off
    vals = flat[plan.lay_idx[slots]].astype(np.float64)
    step = np.maximum(2.0, 0.08 * r)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Depth bins on both sides at once: side 0 the fluid (v < −gap), 1 the pile.
        depth = np.abs(v)
        sel = plan.lay_ok[slots] & (depth > gap)
        bins = np.floor((depth - gap) / step)
        nb = int(bins[sel].max()) + 1 if sel.any() else 1
        side = (np.arange(n)[:, None] * 2 + (v > 0)) * nb
        key = (side + bins)[sel].astype(np.intp)
        cnt = np.bincount(key, minlength=2 * n * nb).reshape(n, 2, nb)
        tot = np.bincount(key, weights=vals[sel], minlength=2 * n * nb).reshape(n, 2, nb)
        level = np.concatenate([level_f, level_p], axis=1)[:, :, None]
        dev = np.abs(tot / np.maximum(cnt, 1) - level) / delta[:, :, None]
        mismatch = np.where(cnt >= 12, dev, 0.0).max(axis=2)
        pi, p_ok = plan.pdms_idx[slots], plan.pdms_ok[slots]
        diffs = flat[pi + 1] - flat[pi]
        pdms_scale = row_robust_scale(diffs, p_ok, floor=0.35) / math.sqrt(2.0)
        pdms = np.where(p_ok.sum(axis=1) >= 20, pdms_scale, np.nan)
        far = np.maximum(gap + 2.0, 0.2 * r)
        vv = plan.fluid_x[slots] * nx + plan.fluid_y[slots] * ny - off
        sel = plan.fluid_ok[slots] & (vv < -far)
        fi = plan.fluid_idx[slots]
        fd = flat[fi + 1] - flat[fi]
        fluid = np.where(
            sel.sum(axis=1) >= 40, row_robust_scale(fd, sel, floor=0.35) / math.sqrt(2.0), np.nan
        )
    return [
        _Layering(float(mismatch[k, 0]), float(mismatch[k, 1]), float(pdms[k]), float(fluid[k]))
        for k in range(n)
    ]


#: Layering: a far-side level this far (share of the contrast) from the level beside the
#: step means a settling suspension, not a pile.
MAX_LEVEL_MISMATCH = 0.25
#: The fluid counts as turbid (haze) when its pixel noise exceeds this factor times the
#: PDMS noise plus 1 grey level (clear fluid and PDMS carry only sensor noise).
TURBID_NOISE_FACTOR = 1.6


def _visible_fraction(cx: float, cy: float, r: float, shape: tuple[int, ...]) -> float:
    """Share of the disc's area inside an image of ``shape`` (32 × 32 sample grid)."""
    g = (np.arange(32) + 0.5) / 16.0 - 1.0
    gx, gy = np.meshgrid(g, g)
    disc = gx * gx + gy * gy < 1.0
    x, y = cx + r * gx[disc], cy + r * gy[disc]
    inside = (x >= -0.5) & (x <= shape[1] - 0.5) & (y >= -0.5) & (y <= shape[0] - 0.5)
    return float(inside.mean())


# --- the measurement -------------------------------------------------------------------------


def measure_surface(
    image: NDArray[Any],
    center_px: tuple[float, float],
    radius_px: float,
    *,
    rim_radius_px: float | None = None,
    rim_edge_width_px: float | None = None,
    window_fraction: float = 0.7,
) -> SurfaceFit:
    """Measure the free surface of the drum with cavity ``radius_px`` at ``center_px``.

    ``rim_radius_px`` is the outer edge of the drum wall (default: a few per cent beyond
    the cavity); the PDMS just outside it is the reference for "clear" pixel noise.
    ``rim_edge_width_px`` is the 20–80 % width of the rim edge (:class:`DrumCircle`), the
    reference for how sharp a pile surface can be in this image; a surface step wider than
    2.5 times it (and than 2.5 px and 3 % of the radius) is a settling front.
    ``window_fraction`` is the share of the chord, centred, whose points are fitted (0.7:
    the central 70 %). Only the drum's bounding box is read. See the module docstring for
    the method and the quality flags; several drums of one frame are measured faster
    together with :func:`measure_surfaces`.
    """
    spec = DrumSpec(center_px, radius_px, rim_radius_px, rim_edge_width_px)
    return measure_surfaces(image, [spec], window_fraction=window_fraction)[0]


def measure_surfaces(
    image: NDArray[Any], drums: Sequence[DrumSpec], *, window_fraction: float = 0.7
) -> list[SurfaceFit]:
    """:func:`measure_surface` for every drum of ``drums``, in that order, in one pass.

    Each drum gets exactly what :func:`measure_surface` would give it; the drums' regions
    are processed together, so a frame of many drums costs little more than one. What
    depends only on where the drums are (masks, sample positions) is computed once per
    set of drum positions and reused on later frames.
    """
    if not 0.1 <= window_fraction <= 1.0:
        raise ValueError(f"window_fraction must be in [0.1, 1], got {window_fraction}")
    img = check_image(image)
    h_img, w_img = int(img.shape[0]), int(img.shape[1])
    results: dict[int, SurfaceFit] = {}
    work: list[_Work] = []
    for index, spec in enumerate(drums):
        cx, cy = float(spec.center_px[0]), float(spec.center_px[1])
        r = float(spec.radius_px)
        if not r > 2.0:
            raise ValueError(f"drum radius must be > 2 px, got {spec.radius_px}")
        rim = (
            float(spec.rim_radius_px) if spec.rim_radius_px is not None else r + max(1.0, 0.03 * r)
        )
        reach = rim + 3.0 + max(3.0, 0.05 * r)
        x0, y0 = max(0, math.floor(cx - reach)), max(0, math.floor(cy - reach))
        w = max(0, min(w_img, math.ceil(cx + reach) + 1) - x0)
        h = max(0, min(h_img, math.ceil(cy + reach) + 1) - y0)
        if h < 8 or w < 8:
            results[index] = SurfaceFit(None, None, OUT_OF_FRAME, reason="drum outside the frame")
            continue
        in_frame = circle_in_frame(cx, cy, r, img.shape)
        edge = spec.rim_edge_width_px
        work.append(_Work(index, cx, cy, r, rim, edge, in_frame, x0, y0, h, w, len(work)))
    if work:
        _measure_batch(img, work, window_fraction, results)
    return [results[i] for i in range(len(drums))]


def _measure_batch(
    img: NDArray[Any], work: list[_Work], window_fraction: float, results: dict[int, SurfaceFit]
) -> None:
    """Steps 1–5 for the drums of ``work`` (regions inside the frame); results by index."""
    h_slot, w_slot = max(wk.h for wk in work), max(wk.w for wk in work)
    stack: FloatImage = np.empty((len(work), h_slot, w_slot), dtype=np.float32)
    for wk in work:
        crop = img[wk.y0 : wk.y0 + wk.h, wk.x0 : wk.x0 + wk.w]
        if crop.ndim == 3:
            crop = grey_region(img, wk.x0, wk.y0, wk.x0 + wk.w, wk.y0 + wk.h)
        stack[wk.slot, : wk.h, : wk.w] = crop
        stack[wk.slot, wk.h :, :] = np.nan  # padding of a smaller region
        stack[wk.slot, : wk.h, wk.w :] = np.nan
    plan = _plan(h_slot, w_slot, tuple((wk.lcx, wk.lcy, wk.r, wk.rim, wk.h, wk.w) for wk in work))
    exact32 = img.ndim == 2 and img.dtype.kind in "ui" and img.dtype.itemsize <= 2
    coarse = _coarse_all(stack, plan, work, exact32)
    live: list[_Work] = []
    for wk in work:
        c = coarse[wk.slot]
        if not isinstance(c, _Coarse):
            quality, reason, eta = c
            # Too little of a drum in view to tell a suspension from a cut-off pile.
            if not wk.in_frame and (
                quality != SUSPENSION or _visible_fraction(wk.cx, wk.cy, wk.r, img.shape) < 0.5
            ):
                quality = OUT_OF_FRAME
            results[wk.index] = SurfaceFit(None, None, quality, two_phase_eta=eta, reason=reason)
            continue
        wk.coarse, wk.line = c, c.line
        wk.level_px = math.ceil(max(3.0, 0.05 * wk.r))
        wk.half_band = math.ceil(max(5.0, 0.1 * wk.r))
        live.append(wk)
    for _ in range(2):
        if not live:
            break
        fines = _fine_all(stack, live, window_fraction)
        again: list[_Work] = []
        for wk in live:
            assert wk.coarse is not None
            res = fines[wk.slot]
            if not isinstance(res, _Fine):
                quality, reason = res
                if wk.fine is not None and quality != SUSPENSION:
                    continue  # keep the first pass
                if not wk.in_frame and quality == POOR_FIT:
                    quality = OUT_OF_FRAME
                results[wk.index] = SurfaceFit(
                    None, None, quality, two_phase_eta=wk.coarse.eta, reason=reason
                )
                continue
            wk.fine, wk.line = res, res.line
            if math.isfinite(res.edge_width):
                wk.blur_px = res.edge_width / _WIDTH_PER_SIGMA
            if math.isfinite(res.edge_width):
                grow = math.ceil(1.5 * res.edge_width + 3.0 * res.rms + 0.5 * res.slope_abs + 2.0)
                wk.half_band = min(max(grow, 3), wk.half_band)
            else:
                # The step did not fit in the band (a blurred edge read along columns that
                # cross it steeply is wider than the first band): read a band twice as wide.
                wk.half_band = min(2 * wk.half_band, max(wk.half_band, math.ceil(0.3 * wk.r)))
            again.append(wk)
        live = again
    layered: list[tuple[_Work, float]] = []
    for wk in work:
        if wk.index in results:
            continue
        final = wk.fine
        assert final is not None
        width_limit = max(2.5, 0.03 * wk.r)
        if wk.edge_ref is not None and math.isfinite(wk.edge_ref):
            width_limit = max(width_limit, 2.5 * wk.edge_ref)
        if not math.isfinite(final.edge_width):
            why = "no sharp step within the band: no pile surface"
            results[wk.index] = _result(wk, None, None, SUSPENSION, why)
        elif final.edge_width > width_limit:
            why = f"diffuse step ({final.edge_width:.1f} px wide): a settling front, no pile"
            results[wk.index] = _result(wk, None, None, SUSPENSION, why)
        else:
            layered.append((wk, wk.half_band + wk.level_px + 2.0))
    if layered:
        for (wk, _), lay in zip(layered, _layering_all(stack, plan, layered), strict=True):
            results[wk.index] = _judge(wk, lay)


def _result(
    wk: _Work, theta: float | None, sigma: float | None, quality: Quality, reason: str
) -> SurfaceFit:
    """The measurement of ``wk`` as reported, with θ and σ (degrees) as given."""
    final, coarse = wk.fine, wk.coarse
    assert final is not None and coarse is not None
    return SurfaceFit(
        theta_image_deg=theta,
        sigma_deg=sigma,
        quality=quality,
        offset_px=final.line.offset,
        n_points=final.n_points,
        inlier_fraction=final.inlier_fraction,
        residual_rms_px=final.rms,
        contrast=final.contrast,
        edge_width_px=final.edge_width,
        two_phase_eta=coarse.eta,
        theta_area_deg=math.degrees(final.theta_area) if final.theta_area is not None else None,
        reason=reason,
    )


def _judge(wk: _Work, lay: _Layering) -> SurfaceFit:
    """Step 5 after the edge-width test: layering, turbidity, coverage and fit quality."""
    final = wk.fine
    assert final is not None
    theta_deg = math.degrees(final.line.theta)
    sigma_deg = math.degrees(final.sigma)
    theta_area_deg = math.degrees(final.theta_area) if final.theta_area is not None else None
    if max(lay.fluid_mismatch, lay.pile_mismatch) > MAX_LEVEL_MISMATCH:
        side = "fluid" if lay.fluid_mismatch >= lay.pile_mismatch else "pile"
        why = f"layered interior ({side} side not uniform): a settling suspension"
        return _result(wk, None, None, SUSPENSION, why)
    fluid_noise = lay.fluid_noise if math.isfinite(lay.fluid_noise) else final.fluid_noise
    if math.isfinite(lay.pdms_noise) and (fluid_noise > TURBID_NOISE_FACTOR * lay.pdms_noise + 1.0):
        why = (
            f"turbid fluid (noise {fluid_noise:.1f} vs {lay.pdms_noise:.1f} grey levels"
            " in the PDMS): suspension"
        )
        return _result(wk, None, None, SUSPENSION, why)
    visible = final.n_points / final.n_expected
    if not wk.in_frame and visible < 0.4:
        return _result(wk, None, None, OUT_OF_FRAME, "too little of the chord is in the frame")
    if final.inlier_fraction < 0.6:
        why = f"only {final.inlier_fraction:.0%} of the edge points fit"
        return _result(wk, theta_deg, sigma_deg, POOR_FIT, why)
    max_sigma = MAX_SIGMA_DEG if wk.blur_px <= 1.0 else MAX_SIGMA_BLURRED_DEG
    if sigma_deg > max_sigma:
        why = f"σθ = {sigma_deg:.2f}° exceeds {max_sigma}°"
        return _result(wk, theta_deg, sigma_deg, POOR_FIT, why)
    area_sigma_deg = math.degrees(final.theta_area_sigma)
    if theta_area_deg is not None and abs(theta_area_deg - theta_deg) > max(
        1.0, 6.0 * math.hypot(sigma_deg, area_sigma_deg)
    ):
        return _result(wk, theta_deg, sigma_deg, POOR_FIT, "edge and area estimates disagree")
    if not wk.in_frame:
        why = "part of the drum is outside the frame"
        return _result(wk, theta_deg, sigma_deg, OUT_OF_FRAME, why)
    if visible < 0.6:
        why = f"edge found on only {visible:.0%} of the chord window"
        return _result(wk, theta_deg, sigma_deg, POOR_FIT, why)
    return _result(wk, theta_deg, sigma_deg, OK, "")
