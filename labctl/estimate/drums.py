"""Finding the drums in a frame: coarse circle search on a reduced image, sub-pixel rim fit.

Coarse search
    A gradient-directed circle Hough transform on a block-reduced copy of the frame (the
    reduction makes the expected radius about 10–22 reduced pixels). Every strong edge
    pixel votes, along its gradient direction and against it (the rim polarity is not
    known), for centres at every radius of the range. Peaks are then scored by their
    *coverage*: the share of the in-frame circumference where a radially oriented edge lies
    at one common distance. With no radius given, octaves of radius from 1/64 of the
    shorter image side up to half of it are searched and the dominant radius wins, so any
    drum photo works; with ``radius_px`` only ±25 % around it is searched.

Sub-pixel refinement (full resolution, only pixels on the rays)
    Radial profiles on 64–360 rays around the coarse centre; on each, the outermost
    significant derivative extremum is the *outer* rim edge (the rim against the uniform
    PDMS, the one edge whose appearance does not depend on what fills the drum), located by
    parabolic interpolation; a robust geometric circle fit (Kåsa start, 3σ rejection,
    Gauss–Newton) gives centre and rim radius. The wall thickness is the median distance to
    the nearest inner edge of opposite polarity; ``radius_px`` is the cavity radius (rim
    radius minus wall), which is what the chord geometry needs.

Assumptions (the spec is silent): drums of one frame share one radius within −20/+25 %;
drums do not overlap, so of two intersecting candidate circles only the one with more
supported rim (coverage × radius) is kept, which removes bubbles, the inner edge of a thick
wall and texture circles; a drum cut by the frame is kept when at least 30 % of its rim
is in the frame and the visible rim is well covered.

Known limit: the drum is found by its rim and its interior against the PDMS. A fluid
within ``FLUID_PDMS_LIMIT_GREY`` grey levels of the PDMS (a dark fluid of the PDMS's own
grey, in inverted contrast) leaves only a thin rim ring: such a drum may be missed, its
pile classed a suspension (about 3 in 40 clear piles in that band), or a wrong circle
found whose θ is then flagged ``poor_fit``; a θ reported ``ok`` stays right.
``tests/test_estimate_robust.py`` holds this limit.

Why this module is long (about 750 lines): drum finding is one pipeline (coarse circle
search, candidate selection, sub-pixel rim and cavity fits) whose stages hand each other
private geometry; its face is :func:`find_drums`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from labctl.estimate.fit import fit_circle, robust_scale
from labctl.estimate.image import (
    FloatImage,
    Floats,
    check_image,
    grey_region,
    reduce,
    sample_bilinear,
    smooth121,
    sobel,
)

#: Expected drum diameter at the full 6000-px-wide camera resolution (100 µm at 0.39 µm/px).
NOMINAL_DIAMETER_PX = 255.0
#: Full camera width in pixels; frames of another width scale the nominal diameter.
NOMINAL_FRAME_WIDTH_PX = 6000

#: Grey levels between fluid and PDMS below which a drum may go unmeasured (module doc).
FLUID_PDMS_LIMIT_GREY = 30.0
#: Blur (Gaussian σ, px) above which a drum's centre comes from the wall integral.
DEFOCUS_PX = 1.2

_REDUCED_RADIUS = 10.0  # lower end of each octave in reduced pixels
_ANGLE_BINS = 48


@dataclass(frozen=True)
class DrumCircle:
    """One drum in image pixels.

    ``center_px`` (x, y) and ``radius_px`` (cavity) come from the sub-pixel rim fit;
    ``rim_radius_px`` is the fitted outer rim edge, ``fit_rms_px`` its residual RMS,
    ``coverage`` the share of in-frame rays on which the rim edge was found and kept,
    ``in_frame`` whether the whole cavity lies inside the image, ``edge_width_px`` the
    sharpness of the rim edge (the reference for how sharp a pile surface can be).
    """

    center_px: tuple[float, float]
    radius_px: float
    rim_radius_px: float
    fit_rms_px: float
    coverage: float
    in_frame: bool
    edge_width_px: float = math.nan
    """20–80 % width of the rim's outer edge (a measure of the optics' blur), px."""


def nominal_radius_px(image_width_px: int) -> float:
    """Drum radius expected at this frame width (255 px across at 6000 px), px."""
    return 0.5 * NOMINAL_DIAMETER_PX * image_width_px / NOMINAL_FRAME_WIDTH_PX


def circle_in_frame(cx: float, cy: float, r: float, shape: tuple[int, ...]) -> bool:
    """Whether the circle lies entirely inside an image of ``shape`` (0.5 px margin)."""
    h, w = shape[0], shape[1]
    return cx - r >= -0.5 and cy - r >= -0.5 and cx + r <= w - 0.5 and cy + r <= h - 0.5


@dataclass(frozen=True)
class _Edges:
    x: Floats
    y: Floats
    ux: Floats
    uy: Floats


def _edges(g: FloatImage, max_edges: int, rel: float = 0.2) -> _Edges:
    """Strong gradient pixels: above 3× the median magnitude and ``rel`` × the 99.9th
    percentile (at most ``max_edges``, the strongest), with unit gradient directions."""
    gs = smooth121(g)
    gx, gy = sobel(gs)
    mag = np.hypot(gx, gy)
    flat = mag.ravel()
    n = flat.size
    k_hi = max(0, n - max(1, n // 1000))
    p999 = float(np.partition(flat, k_hi)[k_hi])
    med = float(np.median(flat))
    thr = max(3.0 * med, rel * p999, 1e-6)
    idx = np.flatnonzero(flat > thr)
    if idx.size > max_edges:
        top = np.argpartition(flat[idx], idx.size - max_edges)[idx.size - max_edges :]
        idx = idx[top]
    yy, xx = np.divmod(idx, g.shape[1])
    m = flat[idx].astype(np.float64)
    return _Edges(
        x=xx.astype(np.float64),
        y=yy.astype(np.float64),
        ux=gx.ravel()[idx] / m,
        uy=gy.ravel()[idx] / m,
    )


def _vote(e: _Edges, r_lo: float, r_hi: float, shape: tuple[int, int]) -> Floats:
    h, w = shape
    radii = np.arange(math.floor(r_lo), math.ceil(r_hi) + 1, 1.0)
    acc = np.zeros(h * w, dtype=np.float64)
    for sign in (1.0, -1.0):
        cx = np.rint(e.x[:, None] + sign * radii[None, :] * e.ux[:, None]).astype(np.intp)
        cy = np.rint(e.y[:, None] + sign * radii[None, :] * e.uy[:, None]).astype(np.intp)
        ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        acc += np.bincount((cy[ok] * w + cx[ok]), minlength=h * w).astype(np.float64)
    a = acc.reshape(h, w)
    p = np.pad(a, 1)
    s = sum(p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    return np.asarray(s)


def _peaks(acc: Floats, min_dist: float, max_peaks: int) -> list[tuple[float, float]]:
    flat = acc.ravel()
    n_top = min(flat.size, max(50, 40 * max_peaks))
    top = np.argpartition(flat, flat.size - n_top)[flat.size - n_top :]
    top = top[np.argsort(-flat[top])]
    floor = 0.15 * float(flat[top[0]]) if top.size else 0.0
    w = acc.shape[1]
    kept: list[tuple[float, float]] = []
    d2 = min_dist * min_dist
    for t in top:
        if flat[t] < floor or len(kept) >= max_peaks:
            break
        y, x = divmod(int(t), w)
        if all((x - kx) ** 2 + (y - ky) ** 2 >= d2 for kx, ky in kept):
            kept.append((float(x), float(y)))
    return kept


def _support(
    e: _Edges, cx: float, cy: float, r_lo: float, r_hi: float, shape: tuple[int, int]
) -> tuple[float, float, float]:
    """(radius, coverage of the in-frame circumference, in-frame fraction) of a candidate.

    The coverage is scaled down when the radially oriented edges are not concentrated at
    the chosen radius (their distance histogram peaks less than 4× above its median), so
    dense texture, which has edges at every distance, scores low.
    """
    dx, dy = e.x - cx, e.y - cy
    d = np.hypot(dx, dy)
    sel = (d >= r_lo - 1.5) & (d <= r_hi + 1.5)
    if sel.sum() < 8:
        return 0.0, 0.0, 0.0
    d, dx, dy = d[sel], dx[sel], dy[sel]
    radial = np.abs(dx * e.ux[sel] + dy * e.uy[sel]) / np.maximum(d, 1e-9)
    good = radial > 0.8
    if good.sum() < 8:
        return 0.0, 0.0, 0.0
    d, dx, dy = d[good], dx[good], dy[good]
    edges = np.arange(r_lo - 1.5, r_hi + 2.0, 0.5)
    hist, _ = np.histogram(d, bins=edges)
    hs = np.convolve(hist.astype(np.float64), np.ones(3), mode="same")
    k = int(np.argmax(hs))
    r = 0.5 * (edges[k] + edges[k + 1])
    # A rim piles its edges up at one distance; texture spreads them over all distances.
    peak_contrast = float(hs[k]) / (float(np.median(hs)) + 1.0)
    sharpness = min(1.0, max(0.0, (peak_contrast - 1.0) / 3.0))
    tol = max(1.0, 0.04 * r)
    on = np.abs(d - r) <= tol
    ang = np.arctan2(dy[on], dx[on])
    bins = np.floor((ang + math.pi) / (2 * math.pi) * _ANGLE_BINS).astype(np.intp) % _ANGLE_BINS
    occupied = np.zeros(_ANGLE_BINS, dtype=bool)
    occupied[bins] = True
    a_c = -math.pi + (np.arange(_ANGLE_BINS) + 0.5) * 2 * math.pi / _ANGLE_BINS
    px, py = cx + r * np.cos(a_c), cy + r * np.sin(a_c)
    h, w = shape
    inside = (px >= 1) & (px <= w - 2) & (py >= 1) & (py <= h - 2)
    n_in = int(inside.sum())
    if n_in == 0:
        return r, 0.0, 0.0
    cov = sharpness * float((occupied & inside).sum()) / n_in
    return r, cov, n_in / _ANGLE_BINS


def _octaves(shape: tuple[int, int], radius_px: float | None) -> list[tuple[float, float]]:
    if radius_px is not None:
        if not radius_px > 0:
            raise ValueError(f"radius_px must be > 0, got {radius_px}")
        return [(0.8 * radius_px, 1.25 * radius_px)]
    short = min(shape)
    lo = max(6.0, short / 64.0)
    hi = 0.55 * short
    out = []
    while lo < hi:
        out.append((lo, min(2.2 * lo, hi)))
        lo *= 2.0
    return out


@dataclass(frozen=True)
class _Candidate:
    x: float
    y: float
    r: float
    coverage: float


def coarse_circles(
    image: NDArray[Any], *, radius_px: float | None = None, max_drums: int | None = None
) -> list[_Candidate]:
    """Coarse drum circles (full-resolution coordinates, ±1 reduced pixel)."""
    img = check_image(image)
    shape = (int(img.shape[0]), int(img.shape[1]))
    cache: dict[int, FloatImage] = {}
    n_peaks = 3 * max_drums + 10 if max_drums else 60
    cands: list[_Candidate] = []
    weak: list[_Candidate] = []
    for r_lo, r_hi in _octaves(shape, radius_px):
        f = max(1, int(r_lo // _REDUCED_RADIUS))
        if f not in cache:
            base = min((k for k in cache if f % k == 0 and k > 1), default=None)
            if base is not None:
                cache[f] = reduce(cache[base], f // base)
            else:
                cache[f] = reduce(img, f)
        g = cache[f]
        if min(g.shape) < 8:
            continue
        gshape = (int(g.shape[0]), int(g.shape[1]))
        lo, hi = r_lo / f, r_hi / f
        e = _edges(g, max_edges=200_000)
        if e.x.size < 8:
            continue
        acc = _vote(e, lo, hi, gshape)
        # A rim against a pile of the PDMS's own grey level is faint: candidates are also
        # scored on weaker edges, used only if the strong edges support no drum at all.
        e_weak = _edges(g, max_edges=400_000, rel=0.07)
        off = 0.5 * (f - 1)
        for px, py in _peaks(acc, min_dist=0.8 * lo, max_peaks=n_peaks):
            for pool, edges in ((cands, e), (weak, e_weak)):
                r, cov, frac = _support(edges, px, py, lo, hi, gshape)
                if frac >= 0.3 and cov >= 0.45:
                    pool.append(_Candidate(px * f + off, py * f + off, r * f, cov))
    return _select(cands, max_drums) or _select(weak, max_drums)


def _select(cands: list[_Candidate], max_drums: int | None) -> list[_Candidate]:
    """Drums among the candidates: non-intersecting circles, best supported arc first.

    Support is coverage × radius (the length of rim that was seen), so a drum beats a
    bubble or texture circle inside it and a partial arc that a smaller circle happens to
    touch. Drums do not overlap: a candidate whose disc intersects an accepted one is
    dropped. The drums share the dominant radius within −20 %/+25 %.
    """
    if not cands:
        return []

    def nms(pool: list[_Candidate]) -> list[_Candidate]:
        kept: list[_Candidate] = []
        for c in sorted(pool, key=lambda c: -c.coverage * c.r):
            if all(math.hypot(c.x - k.x, c.y - k.y) >= 0.95 * (c.r + k.r) for k in kept):
                kept.append(c)
        return kept

    # Pass 1 finds the dominant radius among non-intersecting circles (largest total
    # support within −20/+25 %); pass 2 repeats the suppression among candidates of that
    # radius only, so a wrong circle of another size cannot suppress real drums.
    first = nms(cands)
    totals = [sum(k.coverage * k.r for k in first if 0.8 * c.r <= k.r <= 1.25 * c.r) for c in first]
    r_dom = first[int(np.argmax(totals))].r
    kept = nms([c for c in cands if 0.8 * r_dom <= c.r <= 1.25 * r_dom])
    if max_drums is not None:
        kept = kept[:max_drums]
    return kept


def refine_circle(
    image: NDArray[Any],
    x_px: float,
    y_px: float,
    radius_px: float,
    *,
    search_px: float | tuple[float, float] | None = None,
    smooth: bool | float = False,
) -> DrumCircle | None:
    """Sub-pixel rim fit around a coarse circle; ``None`` if no rim is found there.

    ``radius_px`` may be the cavity or the rim radius: the rays span ``search_px`` px
    inside and outside it (one number for both, or (inside, outside); default
    max(4, 0.15·r) px each way). Only the pixels under the rays are read. ``smooth``
    low-passes the profiles first: ``True`` a light [1 4 6 4 1] filter along and across
    the rays (very noisy images), a number σ (px) a Gaussian of that width along the rays
    (a defocused image: the filter matched to the blur keeps the faint rim edge above the
    noise), at the price of a content-dependent shift of a few tenths of a pixel when the
    wall is thin. The cavity radius comes from the wall integral, which does not depend on
    the blur.
    """
    img = check_image(image)
    r0 = float(radius_px)
    if search_px is None:
        inside = outside = max(4.0, 0.15 * r0)
    elif isinstance(search_px, tuple):
        inside, outside = float(search_px[0]), float(search_px[1])
    else:
        inside = outside = float(search_px)
    n_rays = int(np.clip(round(2 * math.pi * r0 / 2.5), 64, 360))
    step = 0.5
    radii = np.arange(max(1.0, r0 - inside), r0 + outside + step / 2, step)
    ang = (np.arange(n_rays) + 0.5) * 2 * math.pi / n_rays
    ca, sa = np.cos(ang), np.sin(ang)
    x0 = math.floor(x_px - radii[-1] - 2)
    y0 = math.floor(y_px - radii[-1] - 2)
    x1 = math.ceil(x_px + radii[-1] + 3)
    y1 = math.ceil(y_px + radii[-1] + 3)
    roi = grey_region(img, x0, y0, x1, y1)
    ox, oy = max(0, x0), max(0, y0)
    if roi.shape[0] < 4 or roi.shape[1] < 4:
        return None
    xs = x_px - ox + ca[:, None] * radii[None, :]
    ys = y_px - oy + sa[:, None] * radii[None, :]
    prof = sample_bilinear(roi, xs, ys)
    blur_px = 0.0
    if smooth is True:
        prof = _smooth_rays(prof)
    elif smooth:
        blur_px = float(smooth)
        prof = _gauss_rays(prof, blur_px / step)
    deriv = (prof[:, 2:] - prof[:, :-2]) / (2 * step)
    rr = radii[1:-1]
    fin = np.isfinite(deriv)
    # A sample is usable when the profile is inside the image 2 px either side of it.
    half_win = 4
    padded = np.pad(fin, ((0, 0), (half_win, half_win)), constant_values=False)
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half_win + 1, axis=1)
    usable: NDArray[np.bool_] = np.all(windows, axis=-1)
    if int(np.count_nonzero(np.any(usable, axis=1))) < 12:
        return None
    dv = np.where(fin, deriv, 0.0)
    # Pixel noise of the derivative, from beyond the rim (uniform PDMS; MAD is robust to
    # the few rim samples a poor first guess of the radius lets in).
    outer = deriv[:, rr > max(r0 + 3.0, rr[-1] - 0.3 * (rr[-1] - rr[0]))]
    outer = outer[np.isfinite(outer)]
    if outer.size < 50:
        outer = deriv[:, rr > r0 + 3.0]
        outer = outer[np.isfinite(outer)]
    if outer.size < 50:
        outer = deriv[fin]
    noise = robust_scale(outer, floor=1e-3)
    absd = np.abs(dv)
    thr = np.maximum(0.2 * np.where(usable, absd, 0.0).max(axis=1), 5.0 * noise)[:, None]

    def peaks(e: Floats) -> NDArray[np.bool_]:
        pk = np.zeros_like(e, dtype=bool)
        pk[:, 1:-1] = (e[:, 1:-1] >= e[:, :-2]) & (e[:, 1:-1] > e[:, 2:]) & (e[:, 1:-1] >= thr)
        return pk & usable

    def outermost(e: Floats) -> tuple[Floats, NDArray[np.intp]]:
        """Radius and index of the outermost significant local maximum of ``e`` per ray."""
        pk = peaks(e)
        has = pk.any(axis=1)
        last = e.shape[1] - 1 - np.argmax(pk[:, ::-1], axis=1)
        r_out = np.full(e.shape[0], np.nan)
        rows = np.flatnonzero(has)
        k = last[rows]
        em, e0, ep = e[rows, k - 1], e[rows, k], e[rows, k + 1]
        den = em - 2 * e0 + ep
        off = np.where(np.abs(den) > 1e-12, 0.5 * (em - ep) / np.where(den == 0, 1.0, den), 0.0)
        r_out[rows] = rr[k] + np.clip(off, -0.5, 0.5) * step
        return r_out, np.where(has, last, -1)

    found: list[tuple[int, Any, Floats, NDArray[np.intp], float]] = []
    for sign in (1.0, -1.0, 0.0):
        e = absd if sign == 0.0 else sign * dv
        r_edge, k_edge = outermost(e)
        ok = np.isfinite(r_edge)
        if ok.sum() < 12:
            continue
        fit = fit_circle(x_px + ca[ok] * r_edge[ok], y_px + sa[ok] * r_edge[ok])
        if fit is None:
            continue
        keep = np.zeros(ok.size, dtype=bool)
        keep[np.flatnonzero(ok)[fit.inliers]] = True
        found.append((int(fit.inliers.sum()), fit, np.where(keep, r_edge, np.nan), k_edge, sign))
    if not found:
        return None
    # The outer rim edge: the largest circle among the well-supported, tight fits.
    n_best = max(f[0] for f in found)
    rms_best = min(f[1].rms_px for f in found if f[0] >= 0.6 * n_best)
    good = [f for f in found if f[0] >= 0.6 * n_best and f[1].rms_px <= 2.0 * rms_best + 0.2]
    good = [f for f in good if 0.5 * r0 <= f[1].radius_px <= 1.5 * r0]
    if not good:
        return None
    _, fit, r_edge, k_edge, sign = max(good, key=lambda f: f[1].radius_px)
    h, w = img.shape[0], img.shape[1]
    rim_x = fit.x_px + ca * fit.radius_px
    rim_y = fit.y_px + sa * fit.radius_px
    seen = (rim_x >= 2) & (rim_x <= w - 3) & (rim_y >= 2) & (rim_y <= h - 3)
    coverage = float((np.isfinite(r_edge) & seen).sum()) / max(1, int(seen.sum()))
    wall = 0.0
    if sign != 0.0:
        # Inner rim edge: the nearest opposite-polarity extremum inside the outer edge.
        pk = peaks(-sign * dv)
        idx = np.where(pk, np.arange(pk.shape[1])[None, :], -1)
        last_before = np.maximum.accumulate(idx, axis=1)
        rays = np.flatnonzero(np.isfinite(r_edge) & (k_edge > 0))
        k_in = last_before[rays, k_edge[rays] - 1]
        has = k_in >= 0
        thick = r_edge[rays][has] - rr[k_in[has]]
        thick = thick[thick <= max(2.0, 0.15 * r0)]
        if thick.size >= max(8, 0.3 * rays.size):
            wall = float(np.median(thick))
    # The cavity circle from the wall integral, iterated once at its own centre; the rim
    # edge fit only when the interior gives no handle on it (one phase).
    # The window of the wall integral must hold the blurred wall: the blur from the wall
    # edge's width (20–80 % of a Gaussian edge is 1.683 σ), or the smoothing used.
    # On a sharp frame the rim edge fit places the centre best; a defocused one (blur above
    # DEFOCUS_PX, or edges found only on smoothed profiles) takes the wall integral's.
    x_c, y_c, r_cav = fit.x_px, fit.y_px, fit.radius_px - wall
    width = _wall_edge_width(img, x_c, y_c, r_cav, wall, blur_px)
    for _ in range(2):
        if math.isfinite(width):
            blur_px = max(blur_px, width / 1.683)
        defocused = smooth is not False or blur_px > DEFOCUS_PX
        cav = _cavity_circle(img, x_c, y_c, fit.radius_px, wall, blur_px, centre=defocused)
        if cav is None:
            break
        x_c, y_c, r_cav = cav
        width = _wall_edge_width(img, x_c, y_c, r_cav, wall, blur_px)
    return DrumCircle(
        center_px=(x_c, y_c),
        radius_px=r_cav,
        rim_radius_px=fit.radius_px,
        fit_rms_px=fit.rms_px,
        coverage=coverage,
        in_frame=circle_in_frame(x_c, y_c, r_cav, img.shape),
        edge_width_px=width,
    )


def wall_edge_width(
    image: NDArray[Any], center_px: tuple[float, float], radius_px: float, rim_radius_px: float
) -> float:
    """20–80 % width of a known drum's wall edge in this image, px (the optics' blur now).

    What :class:`DrumCircle` holds as ``edge_width_px``, measured again for a drum whose
    position is known: the tracker calls it when the focus may have drifted.
    """
    img = check_image(image)
    wall = max(0.0, rim_radius_px - radius_px)
    width = _wall_edge_width(img, center_px[0], center_px[1], radius_px, wall, 1.0)
    for _ in range(2):  # the window follows the blur it finds
        if not math.isfinite(width):
            break
        width = _wall_edge_width(img, center_px[0], center_px[1], radius_px, wall, width / 1.683)
    return width


def _wall_edge_width(
    img: NDArray[Any], cx: float, cy: float, r_cav: float, wall_px: float, blur_px: float
) -> float:
    """20–80 % width of the wall's outer flank (against the PDMS), px: the optics' blur.

    The profile across the wall, averaged over every ray around the (cavity) centre (the
    middle half of the rays at each radius, which ignores dust, bubbles and the pile
    texture), is followed outward from its extremum in the wall (a dark or a bright wall;
    the cavity edge for a drum without one) to the PDMS plateau; the distance between the
    20 % and 80 % crossings of that rise is the width. A Gaussian blur σ gives 1.68 σ for a
    thick wall (a step) and 1.13 σ for a thin one (a blurred line). NaN when no rise is
    found.
    """
    step = 0.25
    reach = wall_px + 4.0 + 5.0 * blur_px
    u = np.arange(-1.0 - 2.0 * blur_px, reach + step / 2, step)
    n_rays = int(np.clip(round(2 * math.pi * r_cav / 2.0), 64, 720))
    ang = (np.arange(n_rays) + 0.5) * 2 * math.pi / n_rays
    rmax = r_cav + float(u[-1])
    x0, y0 = math.floor(cx - rmax - 2), math.floor(cy - rmax - 2)
    roi = grey_region(img, x0, y0, math.ceil(cx + rmax + 3), math.ceil(cy + rmax + 3))
    ox, oy = max(0, x0), max(0, y0)
    prof = sample_bilinear(
        roi,
        cx - ox + np.cos(ang)[:, None] * (r_cav + u)[None, :],
        cy - oy + np.sin(ang)[:, None] * (r_cav + u)[None, :],
    )
    prof = prof[np.isfinite(prof).all(axis=1)]
    n = prof.shape[0]
    if n < 16:
        return math.nan
    mid = np.sort(prof, axis=0)[n // 4 : n - n // 4].mean(axis=0)
    plateau = float(np.mean(mid[-max(2, round(1.5 / step)) :]))
    in_wall = u <= wall_px + 2.0 + 2.0 * blur_px
    k = int(np.argmax(np.where(in_wall, np.abs(mid - plateau), -1.0)))
    depth = float(mid[k]) - plateau
    if abs(depth) < 1e-6:
        return math.nan
    frac = (mid[k:] - plateau) / depth  # 1 at the extremum, 0 on the plateau
    rel = u[k:]

    def crossing(level: float) -> float:
        below = np.flatnonzero(frac < level)
        if below.size == 0 or below[0] == 0:
            return math.nan
        j = int(below[0])
        return float(
            rel[j - 1] + (frac[j - 1] - level) / (frac[j - 1] - frac[j]) * (rel[j] - rel[j - 1])
        )

    return crossing(0.2) - crossing(0.8)


def _gauss_rays(prof: Floats, sigma: float) -> Floats:
    """Gaussian low-pass of σ ``sigma`` samples along each ray; NaN (outside the image)
    stays NaN and does not leak into valid samples."""
    fin = np.isfinite(prof)
    v = np.where(fin, prof, 0.0)
    w = fin.astype(np.float64)
    half = max(1, math.ceil(3.0 * sigma))
    taps = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    vp = np.pad(v, ((0, 0), (half, half)))
    wp = np.pad(w, ((0, 0), (half, half)))
    n = prof.shape[1]
    num = sum(c * vp[:, k : k + n] for k, c in enumerate(taps))
    den = sum(c * wp[:, k : k + n] for k, c in enumerate(taps))
    with np.errstate(invalid="ignore", divide="ignore"):
        out: Floats = np.where(fin & (den > 0.5 * taps.sum()), num / den, np.nan)
    return out


def _smooth_rays(prof: Floats) -> Floats:
    """Low-pass radial profiles: [1, 4, 6, 4, 1]/16 along each ray (0.5 px steps, σ ≈ 0.5
    px) and [1, 2, 3, 2, 1]/9 across neighbouring rays; NaN (outside the image) stays NaN
    and does not leak into valid samples.
    """
    fin = np.isfinite(prof)
    v = np.where(fin, prof, 0.0)
    w = fin.astype(np.float64)

    def along(a: Floats) -> Floats:
        p = np.pad(a, ((0, 0), (2, 2)))
        return np.asarray(
            (p[:, :-4] + 4 * p[:, 1:-3] + 6 * p[:, 2:-2] + 4 * p[:, 3:-1] + p[:, 4:]) / 16.0
        )

    def across(a: Floats) -> Floats:
        return np.asarray(
            sum(
                c * np.roll(a, k, axis=0)
                for k, c in zip(range(-2, 3), (1, 2, 3, 2, 1), strict=True)
            )
            / 9.0
        )

    num = across(along(v))
    den = across(along(w))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(fin & (den > 0.5), num / np.where(den > 0, den, 1.0), np.nan)
    return out


def _cavity_circle(
    img: NDArray[Any],
    cx: float,
    cy: float,
    rim_px: float,
    wall_hint_px: float,
    blur_px: float,
    *,
    centre: bool,
) -> tuple[float, float, float] | None:
    """Cavity centre (x, y) and radius from the integral of radial profiles across the wall, px.

    Along a ray from inside the cavity (a) to the PDMS (b), a profile with interior level
    I_in up to the cavity radius R(φ), any wall profile, and the PDMS level I_out beyond it
    integrates to S = I_in (R(φ) − a) + I_out (b − R(φ)) + q, where q is the same for
    every ray (the wall's own contrast). Off the true centre by (dx, dy), R(φ) = R + dx cos φ
    + dy sin φ to first order, so a robust linear fit of S + a·I_in − b·I_out against
    (I_in − I_out)·(1, cos φ, sin φ) and a constant over all rays gives R, dx and dy. Rays
    through fluid and through pile have different I_in, which separates R from q. The
    integral is linear in the edge positions, so this is exact for area-sampled images and
    any symmetric blur inside [a, b]: it does not depend on locating the (often sub-pixel,
    low-contrast, or blurred) wall edges, and a defocused frame gives the same circle as a
    sharp one. ``blur_px`` (a Gaussian σ) widens the window so that it holds the blurred
    wall whole. With ``centre`` False only R is fitted (the centre is kept). ``None``
    when the rays do not see two clearly different interiors (a drum of one phase), or
    the result is not inside the wall.
    """
    inner = max(4.0, 0.1 * rim_px, 2.0 * wall_hint_px + 3.0) + 2.5 * blur_px
    outer = max(3.0, 0.05 * rim_px) + 2.5 * blur_px
    step = 0.25
    radii = np.arange(rim_px - inner, rim_px + outer + step / 2, step)
    n_rays = int(np.clip(round(2 * math.pi * rim_px / 2.0), 64, 720))
    ang = (np.arange(n_rays) + 0.5) * 2 * math.pi / n_rays
    x0, y0 = math.floor(cx - radii[-1] - 2), math.floor(cy - radii[-1] - 2)
    roi = grey_region(img, x0, y0, math.ceil(cx + radii[-1] + 3), math.ceil(cy + radii[-1] + 3))
    ox, oy = max(0, x0), max(0, y0)
    prof = sample_bilinear(
        roi,
        cx - ox + np.cos(ang)[:, None] * radii[None, :],
        cy - oy + np.sin(ang)[:, None] * radii[None, :],
    )
    whole = np.isfinite(prof).all(axis=1)
    prof, ang = prof[whole], ang[whole]
    if prof.shape[0] < 24:
        return None
    a, b = float(radii[0]), float(radii[-1])
    n_end = max(2, round(1.5 / step))
    i_in = prof[:, :n_end].mean(axis=1)
    i_out = prof[:, -n_end:].mean(axis=1)
    area = step * (prof.sum(axis=1) - 0.5 * (prof[:, 0] + prof[:, -1]))
    x = i_in - i_out
    y = area + a * i_in - b * i_out
    spread = float(np.percentile(x, 90) - np.percentile(x, 10))
    if spread < 0.2 * float(np.max(np.abs(x))) or spread < 10.0:
        return None
    # The centre only from a full circle of rays: an arc cut by the frame edge leaves the
    # shift along the cut poorly determined, and the rim edge fit gives it better there.
    full = centre and whole.mean() >= 0.95
    columns = [x, x * np.cos(ang), x * np.sin(ang)] if full else [x]
    design = np.column_stack([*columns, np.ones_like(x)])
    keep = np.ones(x.size, dtype=bool)
    sol = np.zeros(design.shape[1])
    for _ in range(3):  # least squares, twice with 3σ rejection (dust, texture, a bubble)
        if keep.sum() < 24:
            return None
        sol, *_ = np.linalg.lstsq(design[keep], y[keep], rcond=None)
        res = y - design @ sol
        keep = np.abs(res - np.median(res[keep])) <= 3.0 * robust_scale(res[keep], floor=1e-6)
    r_cav = float(sol[0])
    dx, dy = (float(sol[1]), float(sol[2])) if len(columns) == 3 else (0.0, 0.0)
    if not (rim_px - inner + 1.0 <= r_cav <= rim_px + 0.5):
        return None
    if math.hypot(dx, dy) > max(2.0, 0.1 * rim_px):
        return None
    return cx + dx, cy + dy, r_cav


def reading_order(centres: list[tuple[float, float]], radius_px: float) -> list[int]:
    """Indices of ``centres`` sorted into rows (top to bottom), then left to right.

    Centres whose y differ by less than one radius belong to one row.
    """
    order = sorted(range(len(centres)), key=lambda i: centres[i][1])
    rows: list[list[int]] = []
    for i in order:
        if rows and abs(centres[i][1] - np.mean([centres[j][1] for j in rows[-1]])) < radius_px:
            rows[-1].append(i)
        else:
            rows.append([i])
    return [i for row in rows for i in sorted(row, key=lambda k: centres[k][0])]


def find_drums(
    image: NDArray[Any],
    *,
    radius_px: float | None = None,
    max_drums: int | None = None,
) -> list[DrumCircle]:
    """All drums of a frame, sub-pixel, in reading order (rows top to bottom, left to right).

    ``radius_px`` is the expected cavity radius in pixels of this image (searched ±25 %);
    ``None`` searches every radius from 1/64 of the shorter image side to half of it.
    ``max_drums`` caps the number returned (best supported first). Drums partly out of
    the frame are returned with ``in_frame=False``.
    """
    img = check_image(image)
    out: list[DrumCircle] = []
    for c in coarse_circles(img, radius_px=radius_px, max_drums=max_drums):
        window = (max(4.0, 0.2 * c.r), max(6.0, 0.3 * c.r))
        # Sharp first; then low-passed profiles for a noisy image, and Gaussians matched
        # to ever stronger defocus (σ in px, relative to the drum size).
        ref: DrumCircle | None = None
        smooth: bool | float = False
        for smooth in (False, True, *(k * max(1.0, 0.02 * c.r) for k in (1.0, 2.0, 4.0))):
            ref = refine_circle(img, c.x, c.y, c.r, search_px=window, smooth=smooth)
            if ref is not None and ref.coverage >= 0.6:
                break
        if ref is None or ref.coverage < 0.25:
            continue
        if math.hypot(ref.center_px[0] - c.x, ref.center_px[1] - c.y) > 0.25 * c.r:
            continue
        # A second pass centred on the refined circle tightens the search window.
        inside = max(2.0, 0.15 * ref.rim_radius_px) + 3.0
        again = refine_circle(
            img,
            *ref.center_px,
            ref.rim_radius_px,
            search_px=(inside, max(6.0, 0.06 * c.r)),
            smooth=smooth,
        )
        out.append(again if again is not None and again.coverage >= 0.25 else ref)
    if not out:
        return []
    r_med = float(np.median([d.radius_px for d in out]))
    order = reading_order([d.center_px for d in out], r_med)
    return [out[i] for i in order]
