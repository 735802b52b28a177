"""What the D7100 behind the 10× objective sees: a greyscale image of the drum field.

API summary (estimators and tests build on these names)::

    RenderConfig(scale=0.25, roll_deg=0.3, rotation_centre_px=None, ...)   frozen
    r = Renderer(world, config=RenderConfig())
    r.render(t_s, *, shutter_s=None, iso=None, f_number=None, seq=0)
        -> NDArray[uint8] (H, W)          deterministic for (seed, t_s, seq, settings)
    r.width_px, r.height_px, r.px_size_m, r.um_per_px, r.roll_deg, r.rotation_centre_px
    r.geometry(stage_angle_deg=None) -> tuple[DrumGeometry, ...]
        DrumGeometry(index, centre_x_px, centre_y_px, radius_px, rim_outer_px,
                     in_frame, visible)     ground truth for drum finding
    r.theta_image_deg(t_s) -> (n,)        world truth + roll: the chord's angle in the image
    r.chords(t_s) -> tuple[ChordGeometry | None, ...]   ideal chord end points per drum
    r.layers(t_s, seq=0) -> tuple[DrumLayers | None, ...]   coverage maps before texture
                                          and noise (the maps render(t_s, seq=seq) uses)
    r.exposure_factor(shutter_s, iso, f_number) -> float

Image conventions: array index ``[row, col]``; x = column (right), y = row (down); pixel
``[i, j]`` is the unit square centred on (x = j, y = i). At ``scale = 1`` the frame is
6000 × 4000 px at 0.39 µm/px (a 100 µm drum is ≈ 256 px across); ``scale`` shrinks the
pixel count, not the field of view (the default 0.25 gives 1500 × 1000 at 1.56 µm/px).

Angles: θ_image = θ_true + roll, positive when a surface rises to the right. A positive
stage angle φ turns the sample counter-clockwise on screen about ``rotation_centre_px``
(default the frame centre): a sample vector (dx, dy) appears turned by ψ = φ + roll as
(dx cos ψ + dy sin ψ, −dx sin ψ + dy cos ψ). Gravity is fixed in the lab: it points along
(sin roll, cos roll) in the image.

What is drawn (transmission × illumination × exposure, then noise):

* uniform PDMS around the drums, each drum wall a dark rim ring just outside radius R;
* clear fluid inside the drum; the pile on the far side of its chord, its free surface
  rough at the grain scale, darker than the fluid and textured by its beads. The beads
  sit on a jittered hexagonal packing fixed to the drum (turning with it); a bead belongs
  to the pile when it lies wholly below the rough free surface. Those of the flowing top
  layer (``flowing_layer_beads`` thick) slide downhill as one sheet as the pile relaxes
  (displacement from the world's accumulated relaxation) and jitter by ~ d/Pe from frame
  to frame; the deeper ones stay put;
* during sedimentation a haze between the flat sediment and the clearing front;
* a smooth separable illumination gradient with vignetting, exposure brightness
  ∝ shutter × ISO / f², sensor noise (pre-generated tiles at per-frame random offsets).

**What a pixel records is the integral over its area of the scene seen through the
optics** (a Gaussian PSF of ``psf_sigma_m``), at any ``scale``, computed analytically:

* every edge (drum wall, rim, free surface) is locally straight at the pixel scale; its
  coverage is the exact area of the unit square on the inner side, convolved with the PSF
  (the pixel's projection on the edge normal is the sum of two uniform variables, plus the
  PSF's Gaussian);
* a transparent bead in transmitted light redistributes the light that crosses it: a
  bright lensing core and a dark surround with no net gain, a difference of two Gaussians
  (σ = 0.30 and 0.55 bead radii) of equal weight. Blurred by the PSF it stays a difference
  of Gaussians, and each Gaussian's integral over a pixel is a product of two error-
  function differences; the texture is the sum over the beads.

A frame at scale s is therefore the (1/s) × (1/s) block average of the full-resolution
frame of the same scene, up to the roughness being sampled per output column and
uint8 rounding (the sensor noise and the haze speckle are drawn per output pixel, at the
same level at every scale).

**The rough free surface is drawn so that its least-squares line is exactly the truth**:
the roughness is an offset constant within each pixel column (or row, when the surface is
steeper than 45° in the image), projected onto the orthogonal complement of {1, x} over
the columns whose centres lie on the chord and, at once, over those on its central
``fit_window_fraction`` (70 %). A symmetric PSF moves no light along a column on average,
so integrating ``DrumLayers.surface`` down each column gives surface heights whose line
fit over either window is the true chord to rounding error.

Why this module is long (about 1250 lines): one renderer. Every layer (beads, the flowing
sheet, the free surface, haze, rims, illumination, noise) integrates the same scene geometry
through the same PSF with the same hash-based texture at any scale, and the layers share the
per-drum static state and the coverage helpers.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from simulators.world import World, WorldState

FloatArray = NDArray[np.float64]
F32Array = NDArray[np.float32]
IntArray = NDArray[np.int64]

FULL_WIDTH_PX = 6000
FULL_HEIGHT_PX = 4000
UM_PER_PX_FULL = 0.39
"""Sample-plane pixel size of the D7100 (3.9 µm pixels) behind a 10× objective."""

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_SQRT3_2 = math.sqrt(3.0) / 2.0
_SQRT1_2 = math.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_STATIC_CACHE = 3
"""Stage angles whose per-drum maps and fixed bead textures are kept."""
_LATTICE_JITTER = 0.45
"""Peak-to-peak disorder of the bead lattice, in lattice pitches (a random packing)."""
_BEAD_SIGMAS = (0.30, 0.55)
"""Widths of a bead's bright core and dark surround (equal weights), in bead radii."""
_SPLAT_REACH = 3.5
"""A bead's pattern is integrated out to this many (blurred) surround widths."""
_EDGE_REACH = 5.0
"""Beyond the pixel's half-projection plus this many PSF widths an edge's coverage is 0/1."""
_QUANTUM = 2.0**-32
"""Bead texture is summed in multiples of this (exact in float64, hence order-free)."""


@dataclass(frozen=True)
class RenderConfig:
    """How the simulated micrograph looks. Lengths in metres, levels relative to the fluid.

    ``scale`` — pixel count relative to the full 6000 × 4000 sensor (field of view fixed);
    ``roll_deg`` — camera roll relative to gravity, degrees (θ_image = θ_true + roll);
    ``rotation_centre_px`` — where the stage axis appears, (x, y) px at this scale;
    ``fluid_level_dn`` — grey level of clear fluid at the frame centre at the reference
    exposure; ``pdms_level``, ``rim_level``, ``pile_level`` — transmissions relative to the
    fluid; ``grain_contrast`` — standard deviation of the pile's bead texture in focus at
    the sample plane (point values, before the PSF and the pixel's area integral, which
    lower it: for 2.68 µm beads to ≈ 0.06 at full resolution, ≈ 0.03 at 1/4 scale), same
    unit;
    ``haze_opacity`` — fraction of light the suspension removes; ``haze_speckle`` — its
    frame-to-frame speckle, per output pixel; ``roughness_fraction`` /
    ``roughness_correlation_fraction`` — rms height and correlation length of the free
    surface, in bead diameters; ``jitter_gain`` — top-bead jitter in units of d/Pe;
    ``front_width_m`` — thickness of the diffuse clearing front; ``illumination_gradient``
    — relative brightness change from the frame centre to the right and bottom edges;
    ``vignetting`` — relative loss at the edges; ``noise_sigma_dn`` — sensor noise per
    output pixel at the reference ISO (scales with √ISO); ``psf_sigma_m`` — standard
    deviation of the optics' Gaussian blur, m (0: none); reference exposure settings define
    brightness 1; ``seed`` — ``None`` uses the world's seed.
    """

    scale: float = 0.25
    roll_deg: float = 0.3
    rotation_centre_px: tuple[float, float] | None = None
    um_per_px_full: float = UM_PER_PX_FULL
    fluid_level_dn: float = 200.0
    pdms_level: float = 0.62
    rim_level: float = 0.22
    rim_width_m: float = 1.5e-6
    pile_level: float = 0.40
    grain_contrast: float = 0.125
    haze_opacity: float = 0.35
    haze_speckle: float = 0.04
    roughness_fraction: float = 0.25
    roughness_correlation_fraction: float = 0.5
    jitter_gain: float = 1.0
    front_width_m: float = 4e-6
    illumination_gradient: tuple[float, float] = (0.08, -0.05)
    vignetting: float = 0.08
    noise_sigma_dn: float = 3.0
    psf_sigma_m: float = 0.4e-6
    reference_shutter_s: float = 1.0 / 125.0
    reference_iso: int = 200
    reference_f_number: float = 1.0
    fit_window_fraction: float = 0.7
    noise_tile_px: int = 1024
    seed: int | None = None

    def __post_init__(self) -> None:
        if not 0.01 <= self.scale <= 1.0:
            raise ValueError(f"RenderConfig.scale must be in [0.01, 1], got {self.scale}")
        if not 0 < self.fit_window_fraction < 1:
            raise ValueError("RenderConfig.fit_window_fraction must be in (0, 1)")
        if self.noise_sigma_dn < 0 or self.fluid_level_dn <= 0:
            raise ValueError("RenderConfig levels must be >= 0 (fluid level > 0)")
        if self.noise_tile_px < 64:
            raise ValueError("RenderConfig.noise_tile_px must be >= 64")
        if self.reference_shutter_s <= 0 or self.reference_iso <= 0:
            raise ValueError("RenderConfig reference exposure must be > 0")
        if self.reference_f_number <= 0:
            raise ValueError("RenderConfig.reference_f_number must be > 0")
        if self.psf_sigma_m < 0 or self.grain_contrast < 0:
            raise ValueError("RenderConfig.psf_sigma_m and grain_contrast must be >= 0")


@dataclass(frozen=True)
class DrumGeometry:
    """Where drum ``index`` is in the image (px at the render scale)."""

    index: int
    centre_x_px: float
    centre_y_px: float
    radius_px: float
    rim_outer_px: float
    in_frame: bool
    """The whole rim ring is inside the frame."""
    visible: bool
    """Some part of the drum is inside the frame."""


@dataclass(frozen=True)
class ChordGeometry:
    """The ideal (roughness-free) chord of one drum's pile or sediment, px.

    ``(x_a, y_a)`` is the left end (smaller s along the chord direction
    (cos θ_image, −sin θ_image)), ``(x_b, y_b)`` the right one; ``axis`` says whether the
    roughness is a per-column (``"columns"``) or per-row (``"rows"``) offset.
    """

    index: int
    theta_image_deg: float
    x_a: float
    y_a: float
    x_b: float
    y_b: float
    length_px: float
    axis: Literal["columns", "rows"]
    settled: bool
    """True for a pile (θ is the truth); False for the sediment during sedimentation."""


@dataclass(frozen=True)
class DrumLayers:
    """One drum's coverage maps on its region of interest, before texture and noise.

    Each map is the fraction of a pixel's area covered, seen through the PSF (what the
    pixel integrates). The ROI's top-left pixel is ``[y0, x0]`` of the frame; all maps
    have the ROI's shape.
    ``surface`` is the coverage of the pile's side of the rough free surface (not cut by
    the drum wall), ``pile = disc · surface``; ``fit_full`` and ``fit_central`` are the
    ROI column (or row, see ``chord.axis``) indices over which the roughness has zero
    mean and zero linear trend.
    """

    index: int
    x0: int
    y0: int
    disc: FloatArray
    ring: FloatArray
    surface: FloatArray
    pile: FloatArray
    haze: FloatArray
    chord: ChordGeometry
    fit_full: NDArray[np.intp]
    fit_central: NDArray[np.intp]


def halfplane_coverage(
    distance: FloatArray,
    nx: FloatArray | float,
    ny: FloatArray | float,
    sigma_px: float = 0.0,
) -> FloatArray:
    """Area of a unit pixel on the inner side of a straight edge, seen through a PSF.

    ``distance`` is the signed distance (px) from the pixel centre to the edge, positive
    when the centre is inside; (nx, ny) is the edge's unit normal; ``sigma_px`` the
    standard deviation of a Gaussian PSF, px (0: the exact geometric area). The pixel's
    projection on the normal is the sum of two uniform variables of widths |nx| and |ny|
    (plus the PSF's Gaussian), so the covered fraction is that distribution's CDF at
    ``distance``: the second difference of the step's second antiderivative.
    """
    ax = np.abs(np.asarray(nx, dtype=np.float64))
    ay = np.abs(np.asarray(ny, dtype=np.float64))
    a = np.maximum(ax, ay)
    b = np.maximum(np.minimum(ax, ay), 1e-6 if sigma_px <= 0 else 1e-4)
    s = 0.5 * (a + b)
    q = 0.5 * (a - b)
    d = np.asarray(distance, dtype=np.float64)
    f = _ramp2(np.stack(np.broadcast_arrays(d + s, d + q, d - q, d - s)), sigma_px)
    cov = (f[0] - f[1] - f[2] + f[3]) / (a * b)
    return np.asarray(np.minimum(np.maximum(cov, 0.0), 1.0), dtype=np.float64)


def _erfc(x: FloatArray) -> FloatArray:
    """Complementary error function, relative error < 1.2e-7 (Chebyshev fit)."""
    z = np.abs(x)
    t = 1.0 / (1.0 + 0.5 * z)
    p = np.full_like(t, 0.17087277)
    for c in (
        -0.82215223,
        1.48851587,
        -1.13520398,
        0.27886807,
        -0.18628806,
        0.09678418,
        0.37409196,
        1.00002368,
    ):
        p = c + t * p
    r = t * np.exp(-z * z - 1.26551223 + t * p)
    return np.asarray(np.where(x >= 0.0, r, 2.0 - r), dtype=np.float64)


def _phi(u: FloatArray) -> FloatArray:
    """Standard normal CDF."""
    return np.asarray(0.5 * _erfc(-_SQRT1_2 * u), dtype=np.float64)


def _ramp2(z: FloatArray, sigma: float) -> FloatArray:
    """E[½ max(z − g, 0)²] for g ~ N(0, σ²): a step's second antiderivative, blurred (px²).

    Evaluated on the tail side (−|z|) and reflected, ½(z² + σ²) − f(−z), so the polynomial
    parts of :func:`halfplane_coverage`'s second difference cancel exactly.
    """
    if sigma <= 0.0:
        zp = np.maximum(z, 0.0)
        return np.asarray(0.5 * zp * zp, dtype=np.float64)
    m = -np.abs(z)
    u = m / sigma
    s2 = sigma * sigma
    tail = 0.5 * (m * m + s2) * _phi(u) + (0.5 * sigma * _INV_SQRT_2PI) * m * np.exp(-0.5 * u * u)
    return np.asarray(np.where(z > 0.0, 0.5 * (z * z + s2) - tail, tail), dtype=np.float64)


def _edge_band(
    a: FloatArray, c: float, other: FloatArray, nx: float, ny: float, sigma: float
) -> tuple[FloatArray, IntArray, FloatArray]:
    """An edge offset per line, depth a[l] + c·other[k] (px): its 0/1 map (K, L) by the sign
    of the depth at pixel centres, and the rows ``near`` (and their depths) within reach.

    ``other`` is the pixel coordinate along each line (unit steps, px) and |c| ≥ 1/√2 the
    depth gained per pixel along it; beyond reach the coverage is 0 or 1, so the map is
    exact once ``out[near, l]`` is set to :func:`halfplane_coverage` of the depths.
    """
    k_n = len(other)
    kstar = -a / c - other[0]
    kk = np.arange(k_n, dtype=np.float64)[:, np.newaxis]
    out = np.asarray((kk > kstar) if c > 0 else (kk < kstar), dtype=np.float64)
    reach = 0.5 * (abs(nx) + abs(ny)) + _EDGE_REACH * sigma
    hb = math.ceil(reach / abs(c) + 0.5)
    near = np.rint(kstar).astype(np.int64)[np.newaxis, :] + np.arange(-hb, hb + 1)[:, np.newaxis]
    near = np.minimum(np.maximum(near, 0), k_n - 1)
    return out, near, a[np.newaxis, :] + c * other[near]


def _ring_coverage(
    radius: float, rho: FloatArray, dx: FloatArray, dy: FloatArray, sigma: float
) -> FloatArray:
    """Coverage of the disc of ``radius`` (px) about the drum centre; rho, dx, dy per pixel."""
    d = radius - rho
    out = np.asarray(d > 0.0, dtype=np.float64)
    m = np.abs(d) < 1.0 + _EDGE_REACH * sigma
    safe = np.maximum(rho[m], 1e-12)
    out[m] = halfplane_coverage(d[m], dx[m] / safe, dy[m] / safe, sigma)
    return out


def _mix64(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """splitmix64 finaliser (array in, array out; wraps modulo 2⁶⁴)."""
    x = x ^ (x >> _S30)
    x = x * _M2
    x = x ^ (x >> _S27)
    x = x * _M3
    return np.asarray(x ^ (x >> _S31), dtype=np.uint64)


def _site_hash(
    i: NDArray[np.int64], j: NDArray[np.int64], key: NDArray[np.uint64] | np.uint64
) -> NDArray[np.uint64]:
    """Deterministic 64-bit hash per lattice site (i, j) and key (wraps modulo 2⁶⁴)."""
    ui = (i + (1 << 31)).astype(np.uint64)
    uj = (j + (1 << 31)).astype(np.uint64)
    return _mix64(ui * _M1 ^ _mix64(uj ^ key))


def _field(h: NDArray[np.uint64], k: int) -> FloatArray:
    """The k-th 16-bit field of a hash as a uniform number in [0, 1)."""
    return np.asarray(
        ((h >> np.uint64(16 * k)) & np.uint64(0xFFFF)).astype(np.float64) * (1.0 / 65536.0),
        dtype=np.float64,
    )


def _key(*parts: int) -> int:
    """Fold integers into one 64-bit key."""
    h = 0xCBF29CE484222325
    for p in parts:
        h ^= p & 0xFFFFFFFFFFFFFFFF
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def _time_bits(t_s: float) -> int:
    return int(np.float64(t_s).view(np.uint64))


def _rotate(dx: FloatArray, dy: FloatArray, psi_rad: float) -> tuple[FloatArray, FloatArray]:
    """Turn image vectors by ψ counter-clockwise on screen (y down)."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return dx * c + dy * s, -dx * s + dy * c


class _Profile:
    """A Gaussian-correlated random profile r(s), a sum of random cosines (seeded).

    ``sigma`` is its rms and ``corr`` its correlation length, in the unit of s.
    """

    def __init__(self, key: int, sigma: float, corr: float, n_modes: int = 48) -> None:
        rng = np.random.default_rng(key)
        self.k = rng.standard_normal(n_modes) / corr
        self.phase = rng.uniform(0.0, 2.0 * math.pi, n_modes)
        self.amp = sigma * math.sqrt(2.0 / n_modes)

    def modes(self, shift: float = 0.0) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Wave numbers, phases and amplitudes of r(s − shift) = Σ amp cos(k s + phase)."""
        return self.k, self.phase - shift * self.k, np.full(len(self.k), self.amp)


def _lattice_sites(
    d: float,
    n: tuple[float, float],
    n_range: tuple[float, float],
    t: tuple[float, float],
    t_range: tuple[float, float],
) -> tuple[IntArray, IntArray]:
    """Indices (i, j) of the bead lattice sites whose nominal position is in a rectangle.

    The lattice has pitch ``d`` (µm): row j at v = j·d√3/2, site i at u = (i + (j mod 2)/2)·d.
    The rectangle is n_range[0] ≤ n·(u, v) ≤ n_range[1], t_range[0] ≤ t·(u, v) ≤ t_range[1]
    for orthogonal unit vectors n and t (material frame, µm).
    """
    row_h = d * _SQRT3_2
    cv = [n[1] * a + t[1] * b for a in n_range for b in t_range]
    j = np.arange(math.floor(min(cv) / row_h), math.ceil(max(cv) / row_h) + 1, dtype=np.int64)
    v = j * row_h
    lo = np.full(len(j), -np.inf)
    hi = np.full(len(j), np.inf)
    for (ku, kv), (r0, r1) in ((n, n_range), (t, t_range)):
        if abs(ku) > 1e-12:
            e0, e1 = (r0 - kv * v) / ku, (r1 - kv * v) / ku
            lo = np.maximum(lo, np.minimum(e0, e1))
            hi = np.minimum(hi, np.maximum(e0, e1))
        else:
            inside = (r0 <= kv * v) & (kv * v <= r1)
            lo = np.where(inside, lo, np.inf)
            hi = np.where(inside, hi, -np.inf)
    ok = np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)
    odd = (j & 1) * 0.5
    i_lo = np.where(ok, np.ceil(np.where(ok, lo, 0.0) / d - odd), 0.0).astype(np.int64)
    i_hi = np.where(ok, np.floor(np.where(ok, hi, 0.0) / d - odd), -1.0).astype(np.int64)
    count = np.maximum(i_hi - i_lo + 1, 0)
    total = int(count.sum())
    first = np.cumsum(count) - count
    i = np.repeat(i_lo, count) + (np.arange(total, dtype=np.int64) - np.repeat(first, count))
    return i, np.repeat(j, count)


def _bead_sites(
    i: IntArray, j: IntArray, key: np.uint64, d: float, sd_rel: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centres (u, v) and radii of the beads at lattice sites (i, j) of packing ``key``, µm.

    A jittered hexagonal packing of pitch ``d`` with polydisperse radii (relative standard
    deviation ``sd_rel``, triangular distribution).
    """
    h = _site_hash(i, j, key)
    odd = (j & 1).astype(np.float64) * 0.5
    u = (i + odd + _LATTICE_JITTER * (_field(h, 0) - 0.5)) * d
    v = (j + _LATTICE_JITTER * (_field(h, 1) - 0.5)) * (d * _SQRT3_2)
    rad = 0.5 * d * (1.0 + sd_rel * math.sqrt(6.0) * (_field(h, 2) + _field(h, 3) - 1.0))
    return u, v, np.asarray(rad, dtype=np.float64)


@functools.lru_cache(maxsize=8)
def _bead_field_std(sd_rel: float) -> float:
    """Point standard deviation of the texture of unit-weight beads (no PSF, no pixel).

    Each bead adds r²[N(σ₁r) − N(σ₂r)] (N a normalised 2-D Gaussian), which does not depend
    on the bead size in absolute terms; measured on a patch of the packing of diameter 2.
    """
    d = 2.0
    ii, jj = np.meshgrid(np.arange(-12, 13), np.arange(-14, 15))
    u, v, rad = _bead_sites(
        ii.ravel().astype(np.int64), jj.ravel().astype(np.int64), np.uint64(0x5EED), d, sd_rel
    )
    pts = np.random.default_rng(0x7E7).uniform(-12.0, 12.0, (3000, 2))
    r2 = (pts[:, 0:1] - u) ** 2 + (pts[:, 1:2] - v) ** 2
    val = np.zeros(len(pts))
    for k, sk in enumerate(_BEAD_SIGMAS):
        w = (sk * rad) ** 2
        sign = 1.0 if k == 0 else -1.0
        val += sign * (np.exp(-0.5 * r2 / w) * (rad**2 / (2.0 * math.pi * w))).sum(axis=1)
    return float(val.std())


def _project_out_lines(
    values: FloatArray, coord: FloatArray, full: NDArray[np.intp], central: NDArray[np.intp]
) -> FloatArray:
    """Remove from ``values`` any mean and linear trend in ``coord`` over both index sets.

    Projects onto the orthogonal complement of span{1, x} on ``full`` and on ``central``
    (four vectors, orthonormalised by QR), so a least-squares line through values on
    either set has zero intercept and zero slope.
    """
    n = len(values)
    basis: list[FloatArray] = []
    for idx in (full, central):
        if len(idx) == 0:
            continue
        one = np.zeros(n)
        one[idx] = 1.0
        lin = np.zeros(n)
        lin[idx] = coord[idx] - coord[idx].mean()
        basis.append(one)
        if len(idx) > 1:
            basis.append(lin)
    if not basis:
        return values
    q, rmat = np.linalg.qr(np.stack(basis, axis=1))
    keep = np.abs(np.diag(rmat)) > 1e-9 * max(1.0, float(np.abs(rmat).max()))
    q = q[:, keep]
    return np.asarray(values - q @ (q.T @ values), dtype=np.float64)


@dataclass
class _DrumStatic:
    """Per drum and stage angle: ROI, pixel coordinates, wall coverage and fixed layers."""

    geom: DrumGeometry
    ys: slice
    xs: slice
    dx1: FloatArray
    """(w,) pixel-column x minus the drum centre, px."""
    dy1: FloatArray
    """(h,) pixel-row y minus the drum centre, px."""
    disc: FloatArray
    outer: FloatArray
    illum: FloatArray
    base: FloatArray
    """Illumination × transmission of PDMS, rim and clear fluid."""
    pile_gain: FloatArray
    """Illumination × disc × (pile level − 1): what the pile's coverage adds."""


@dataclass
class _Beads:
    """One drum's packing for one generation: centres (material frame) and radii, µm."""

    u: FloatArray
    v: FloatArray
    rad: FloatArray


@dataclass
class _Sheet:
    """Sites of one packing in a material-frame rectangle (see :func:`_lattice_sites`),
    a superset of the flowing layer's sources: lattice indices, bead centres and radii, µm.
    """

    n: tuple[float, float]
    n_range: tuple[float, float]
    t: tuple[float, float]
    t_range: tuple[float, float]
    i: IntArray
    j: IntArray
    u: FloatArray
    v: FloatArray
    rad: FloatArray

    def covers(
        self,
        n: tuple[float, float],
        n_range: tuple[float, float],
        t: tuple[float, float],
        t_range: tuple[float, float],
    ) -> bool:
        """Whether the rectangle (same parametrisation) lies inside this one."""
        for a in n_range:
            for b in t_range:
                x, y = n[0] * a + t[0] * b, n[1] * a + t[1] * b
                pn = self.n[0] * x + self.n[1] * y
                pt = self.t[0] * x + self.t[1] * y
                if not (self.n_range[0] <= pn <= self.n_range[1]):
                    return False
                if not (self.t_range[0] <= pt <= self.t_range[1]):
                    return False
        return True


@dataclass
class _FixedTexture:
    """The beads of one drum below its flowing layer, integrated over the pixels (ROI map).

    ``dx``, ``dy`` are every bead's centre relative to the drum centre (px) at one stage
    angle, ``rad`` its radius (µm); ``image`` holds those where ``member`` is set.
    """

    image: FloatArray
    dx: FloatArray
    dy: FloatArray
    rad: FloatArray
    member: NDArray[np.bool_]


@dataclass
class _Change:
    """Beads to add (sign +1) to or remove (−1) from a fixed texture: ROI px, µm."""

    x: FloatArray
    y: FloatArray
    rad: FloatArray
    sign: FloatArray
    member: NDArray[np.bool_]
    """The fixed texture's membership once applied."""


@dataclass
class _Surface:
    """One drum's free surface in one frame (px at the render scale)."""

    chord: ChordGeometry
    z_px: float
    nx: float
    ny: float
    rough: FloatArray
    """Normal offset of the surface per ROI column (or row, see ``chord.axis``), px."""
    surface: FloatArray
    front: FloatArray | None
    full: NDArray[np.intp]
    central: NDArray[np.intp]
    disp_um: float
    """Displacement of the flowing layer along the chord direction, µm."""


class Renderer:
    """Renders a :class:`World` as the microscope camera sees it (see module docstring)."""

    def __init__(self, world: World, config: RenderConfig | None = None) -> None:
        self.world = world
        self.config = cfg = config if config is not None else RenderConfig()
        self.seed = world.seed if cfg.seed is None else int(cfg.seed)
        self.width_px = round(FULL_WIDTH_PX * cfg.scale)
        self.height_px = round(FULL_HEIGHT_PX * cfg.scale)
        self.um_per_px = cfg.um_per_px_full / cfg.scale
        self.px_size_m = self.um_per_px * 1e-6
        self.roll_deg = cfg.roll_deg
        self.rotation_centre_px: tuple[float, float] = (
            cfg.rotation_centre_px
            if cfg.rotation_centre_px is not None
            else ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)
        )
        sc = world.config
        self._d_um = d = sc.diameter_m * 1e6
        self._sd_rel = sc.diameter_sd_m / sc.diameter_m
        self._drum_r_um = world.drum_radius_m * 1e6
        self._radius_px = world.drum_radius_m / self.px_size_m
        self._rim_px = cfg.rim_width_m / self.px_size_m
        self._psf_um = cfg.psf_sigma_m * 1e6
        self._psf_px = self._psf_um / self.um_per_px
        self._margin = 3 + math.ceil(_EDGE_REACH * self._psf_px) + math.ceil(self._rim_px)
        self._layer_um = world.flowing_layer_m * 1e6
        self._jitter_um = world.jitter_amplitude_m * 1e6 * cfg.jitter_gain
        self._flow_gain_um = world.surface_flow_gain_m_per_rad * 1e6
        # Bead texture: weight per µm² of bead radius², per pixel area; pattern reach, px.
        self._bead_amp = cfg.grain_contrast / _bead_field_std(self._sd_rel) / self.um_per_px**2
        rad_max = 0.5 * d * (1.0 + self._sd_rel * math.sqrt(6.0))
        self._rad_min_um = 0.5 * d * (1.0 - self._sd_rel * math.sqrt(6.0))
        sig_max = math.hypot(_BEAD_SIGMAS[1] * rad_max, self._psf_um) / self.um_per_px
        self._reach = math.ceil(_SPLAT_REACH * sig_max + 0.5)
        self._site_margin_um = 0.5 * _LATTICE_JITTER * math.hypot(d, d * _SQRT3_2) + 1e-3 * d
        gx, gy = cfg.illumination_gradient
        xn = (np.arange(self.width_px) - (self.width_px - 1) / 2.0) / (self.width_px / 2.0)
        yn = (np.arange(self.height_px) - (self.height_px - 1) / 2.0) / (self.height_px / 2.0)
        self._fx = ((1.0 + gx * xn) * (1.0 - cfg.vignetting * xn**2)).astype(np.float64)
        self._fy = ((1.0 + gy * yn) * (1.0 - cfg.vignetting * yn**2)).astype(np.float64)
        tile = cfg.noise_tile_px
        self._noise = (
            np.random.default_rng(_key(self.seed, 0x401)).standard_normal((tile, tile))
        ).astype(np.float32)
        self._static: dict[float, list[_DrumStatic | None]] = {}
        self._fixed: dict[tuple[int, float, int], _FixedTexture] = {}
        self._beads: dict[tuple[int, int], _Beads] = {}
        self._sheets: dict[tuple[int, int], _Sheet] = {}
        self._profiles: dict[tuple[int, int], _Profile] = {}
        self._lock = threading.RLock()

    # ---------------------------------------------------------------- geometry

    def geometry(self, stage_angle_deg: float | None = None) -> tuple[DrumGeometry, ...]:
        """Each drum's centre and radius in the image at a stage angle (default: now)."""
        phi = self.world.stage_angle_deg() if stage_angle_deg is None else stage_angle_deg
        psi = math.radians(phi + self.roll_deg)
        pos = self.world.drum_positions_m / self.px_size_m
        ux, uy = _rotate(pos[:, 0], pos[:, 1], psi)
        cx0, cy0 = self.rotation_centre_px
        out: list[DrumGeometry] = []
        r, ro = self._radius_px, self._radius_px + self._rim_px
        for i in range(len(pos)):
            cx, cy = cx0 + float(ux[i]), cy0 + float(uy[i])
            inside = (
                cx - ro >= -0.5
                and cy - ro >= -0.5
                and cx + ro <= self.width_px - 0.5
                and cy + ro <= self.height_px - 0.5
            )
            vis = (
                cx + ro > -0.5
                and cy + ro > -0.5
                and cx - ro < self.width_px - 0.5
                and cy - ro < self.height_px - 0.5
            )
            out.append(DrumGeometry(i, cx, cy, r, ro, inside, vis))
        return tuple(out)

    def theta_image_deg(self, t_s: float | None = None) -> FloatArray:
        """Every drum's chord angle in the image, degrees: world truth + roll."""
        return np.asarray(self.world.true_theta_deg(t_s) + self.roll_deg, dtype=np.float64)

    def exposure_factor(
        self, shutter_s: float | None, iso: int | None, f_number: float | None
    ) -> float:
        """Brightness relative to the reference exposure: shutter × ISO / f²."""
        cfg = self.config
        sh = cfg.reference_shutter_s if shutter_s is None else shutter_s
        gain = cfg.reference_iso if iso is None else iso
        fn = cfg.reference_f_number if f_number is None else f_number
        if sh <= 0 or gain <= 0 or fn <= 0:
            raise ValueError("shutter, ISO and f-number must be > 0")
        return (
            (sh / cfg.reference_shutter_s)
            * (gain / cfg.reference_iso)
            * (cfg.reference_f_number / fn) ** 2
        )

    def _statics(self, stage_angle_deg: float) -> list[_DrumStatic | None]:
        cached = self._static.get(stage_angle_deg)
        if cached is not None:
            return cached
        # Keep the last few stage angles only (a full-resolution entry is ~50 MB).
        while len(self._static) >= _STATIC_CACHE:
            oldest = next(iter(self._static))
            del self._static[oldest]
            for k in [k for k in self._fixed if k[1] == oldest]:
                del self._fixed[k]
        cfg = self.config
        out: list[_DrumStatic | None] = []
        hs = self._radius_px + self._margin
        for g in self.geometry(stage_angle_deg):
            x0 = max(math.floor(g.centre_x_px - hs), 0)
            x1 = min(math.ceil(g.centre_x_px + hs) + 1, self.width_px)
            y0 = max(math.floor(g.centre_y_px - hs), 0)
            y1 = min(math.ceil(g.centre_y_px + hs) + 1, self.height_px)
            if x1 <= x0 or y1 <= y0:
                out.append(None)
                continue
            dx1 = np.arange(x0, x1, dtype=np.float64) - g.centre_x_px
            dy1 = np.arange(y0, y1, dtype=np.float64) - g.centre_y_px
            rho = np.hypot(dx1[np.newaxis, :], dy1[:, np.newaxis])
            dx = np.broadcast_to(dx1[np.newaxis, :], rho.shape)
            dy = np.broadcast_to(dy1[:, np.newaxis], rho.shape)
            disc = _ring_coverage(g.radius_px, rho, dx, dy, self._psf_px)
            outer = _ring_coverage(g.rim_outer_px, rho, dx, dy, self._psf_px)
            illum = np.multiply.outer(self._fy[y0:y1], self._fx[x0:x1])
            base = illum * (cfg.pdms_level * (1.0 - outer) + cfg.rim_level * (outer - disc) + disc)
            pile_gain = illum * disc * (cfg.pile_level - 1.0)
            out.append(
                _DrumStatic(
                    g,
                    slice(y0, y1),
                    slice(x0, x1),
                    dx1,
                    dy1,
                    disc,
                    outer,
                    illum,
                    base,
                    pile_gain,
                )
            )
        self._static[stage_angle_deg] = out
        return out

    # ---------------------------------------------------------------- texture

    def _pile_key(self, index: int, gen: int) -> np.uint64:
        return np.uint64(_key(self.seed, index, gen, 0x6A))

    def _packing(self, index: int, gen: int) -> _Beads:
        """Every bead of drum ``index``'s pile ``gen`` that fits inside the drum."""
        beads = self._beads.get((index, gen))
        if beads is None:
            for k in [k for k in self._beads if k[0] == index]:
                del self._beads[k]
            r = self._drum_r_um
            m = r + self._site_margin_um
            i, j = _lattice_sites(self._d_um, (1.0, 0.0), (-m, m), (0.0, 1.0), (-m, m))
            u, v, rad = _bead_sites(i, j, self._pile_key(index, gen), self._d_um, self._sd_rel)
            inside = np.hypot(u, v) <= r - rad
            beads = _Beads(u[inside], v[inside], rad[inside])
            self._beads[(index, gen)] = beads
        return beads

    def _splat(
        self,
        shapes: list[tuple[int, int]],
        slot: IntArray,
        x: FloatArray,
        y: FloatArray,
        rad_um: FloatArray,
        sign: FloatArray | None = None,
    ) -> list[FloatArray]:
        """Pixel integrals of the beads' light pattern, seen through the PSF; one map per shape.

        Bead b, of radius ``rad_um[b]`` (µm), is centred at (``x[b]``, ``y[b]``) px in the ROI
        ``shapes[slot[b]]`` (h, w). Its pattern A r²[N(σ₁) − N(σ₂)] with σₖ² = (sₖ r)² + σ_psf²
        is integrated over each pixel exactly (error-function differences per axis), times
        ``sign[b]`` (±1; default +1). Every term is a multiple of 2⁻³², so sums are exact and
        adding then removing a bead restores a map bit for bit.
        """
        p = self._reach
        pad = 2 * p
        hw = np.array(shapes, dtype=np.int64).reshape(-1, 2)
        hp, wp = hw[:, 0] + 2 * pad, hw[:, 1] + 2 * pad
        sizes = hp * wp
        base = np.cumsum(sizes) - sizes
        total = int(sizes.sum())
        cx = np.rint(x).astype(np.int64)
        cy = np.rint(y).astype(np.int64)
        ok = (cx >= -p) & (cx < hw[slot, 1] + p) & (cy >= -p) & (cy < hw[slot, 0] + p)
        if not np.all(ok):
            slot, x, y, rad_um, cx, cy = slot[ok], x[ok], y[ok], rad_um[ok], cx[ok], cy[ok]
            if sign is not None:
                sign = sign[ok]
        if len(x) == 0:
            buf = np.zeros(total)
        else:
            sig = np.hypot(np.multiply.outer(rad_um, _BEAD_SIGMAS), self._psf_um) / self.um_per_px
            inv = 1.0 / np.maximum(sig, 1e-9)[:, :, np.newaxis]
            edges = np.arange(2 * p + 2, dtype=np.float64) - p - 0.5
            ex = (cx - x)[:, np.newaxis, np.newaxis] + edges
            ey = (cy - y)[:, np.newaxis, np.newaxis] + edges
            mx = np.diff(_phi(ex * inv), axis=2)
            my = np.diff(_phi(ey * inv), axis=2)
            amp = (self._bead_amp / _QUANTUM) * rad_um * rad_um
            if sign is not None:
                amp = amp * sign
            w = my[:, 0, :, np.newaxis] * mx[:, 0, np.newaxis, :]
            w -= my[:, 1, :, np.newaxis] * mx[:, 1, np.newaxis, :]
            w *= amp[:, np.newaxis, np.newaxis]
            w = np.rint(w) * _QUANTUM
            steps = np.arange(-p, p + 1, dtype=np.int64)
            rows = (cy + pad)[:, np.newaxis] + steps
            cols = (cx + pad)[:, np.newaxis] + steps
            rows = base[slot][:, np.newaxis] + rows * wp[slot][:, np.newaxis]
            idx = rows[:, :, np.newaxis] + cols[:, np.newaxis, :]
            buf = np.asarray(
                np.bincount(idx.ravel(), weights=w.ravel(), minlength=total), dtype=np.float64
            )
        return [
            buf[int(base[k]) : int(base[k] + sizes[k])].reshape(int(hp[k]), int(wp[k]))[
                pad : pad + h, pad : pad + w
            ]
            for k, (h, w) in enumerate(shapes)
        ]

    def _depth_px(
        self, sf: _Surface, st: _DrumStatic, dx: FloatArray, dy: FloatArray
    ) -> FloatArray:
        """Depth below the rough surface (px) of points (dx, dy) px from the drum centre."""
        if sf.chord.axis == "columns":
            k = np.rint(dx - st.dx1[0]).astype(np.int64)
        else:
            k = np.rint(dy - st.dy1[0]).astype(np.int64)
        off = sf.rough[np.minimum(np.maximum(k, 0), len(sf.rough) - 1)]
        return np.asarray(sf.z_px + off - (sf.nx * dx + sf.ny * dy), dtype=np.float64)

    def _fixed_texture(
        self, st: _DrumStatic, ws: WorldState, sf: _Surface, psi: float
    ) -> tuple[_FixedTexture, _Change | None]:
        """The drum's beads below the flowing layer (cached per stage angle), and the beads
        that crossed the layer's lower boundary since (to add to or remove from its image).

        That boundary is the chord line ``flowing_layer_beads`` deep (the roughness and its
        jitter stay within the layer).
        """
        index = st.geom.index
        gen = int(ws.generation[index])
        key = (index, ws.stage_angle_deg, gen)
        layer = self._layer_um / self.um_per_px
        ox, oy = -float(st.dx1[0]), -float(st.dy1[0])
        fixed = self._fixed.get(key)
        if fixed is not None:
            below = sf.z_px - (sf.nx * fixed.dx + sf.ny * fixed.dy) >= layer
            changed = below != fixed.member
            if not np.any(changed):
                return fixed, None
            return fixed, _Change(
                fixed.dx[changed] + ox,
                fixed.dy[changed] + oy,
                fixed.rad[changed],
                np.where(below[changed], 1.0, -1.0),
                below,
            )
        beads = self._packing(index, gen)
        um = self.um_per_px
        bdx, bdy = _rotate(beads.u / um, beads.v / um, psi)
        use = sf.z_px - (sf.nx * bdx + sf.ny * bdy) >= layer
        image = self._splat(
            [st.disc.shape],
            np.zeros(int(use.sum()), dtype=np.int64),
            bdx[use] + ox,
            bdy[use] + oy,
            beads.rad[use],
        )[0]
        fixed = _FixedTexture(image.copy(), bdx, bdy, beads.rad, use)
        for k in [k for k in self._fixed if k[0] == index and k[1] == key[1] and k[2] != gen]:
            del self._fixed[k]
        self._fixed[key] = fixed
        return fixed, None

    def _frame_beads(
        self,
        st: _DrumStatic,
        ws: WorldState,
        sf: _Surface,
        psi: float,
        frame_key: int,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """This frame's beads of the flowing layer: ROI x, y (px) and radii (µm).

        The sheet is the packing displaced along the chord by the flow; a bead is in it
        when wholly below the rough surface and above the layer's lower boundary (the chord
        line ``flowing_layer_beads`` deep); it is then jittered.
        """
        index = st.geom.index
        gen = int(ws.generation[index])
        um = self.um_per_px
        ox, oy = -float(st.dx1[0]), -float(st.dy1[0])
        # The sheet, in the material frame: n·q within the layer, t·q on the drum.
        c, s = math.cos(psi), math.sin(psi)
        nu, nv = sf.nx * c - sf.ny * s, sf.nx * s + sf.ny * c
        beta = math.radians(sf.chord.theta_image_deg)
        tx, ty = math.cos(beta), -math.sin(beta)
        tu, tv = tx * c - ty * s, tx * s + ty * c
        rmax_um = (float(np.abs(sf.rough).max()) if len(sf.rough) else 0.0) * um
        z_um = sf.z_px * um
        r_um = self._drum_r_um
        mg = self._site_margin_um
        disp = sf.disp_um
        key = self._pile_key(index, gen)
        n_range = (z_um - self._layer_um - mg, z_um - self._rad_min_um + rmax_um + mg)
        t_range = (-r_um - mg - disp, r_um + mg - disp)
        sheet = self._sheets.get((index, gen))
        if sheet is None or not sheet.covers((nu, nv), n_range, (tu, tv), t_range):
            # Enumerate with room for the chord to turn and the layer to slide a little.
            for k in [k for k in self._sheets if k[0] == index]:
                del self._sheets[k]
            d = self._d_um
            nr = (n_range[0] - d, n_range[1] + d)
            tr = (t_range[0] - 2.0 * d, t_range[1] + 2.0 * d)
            i, j = _lattice_sites(d, (nu, nv), nr, (tu, tv), tr)
            u, v, r = _bead_sites(i, j, key, d, self._sd_rel)
            sheet = _Sheet((nu, nv), nr, (tu, tv), tr, i, j, u, v, r)
            self._sheets[(index, gen)] = sheet
        ii, jj, rad = sheet.i, sheet.j, sheet.rad
        qu, qv = sheet.u + disp * tu, sheet.v + disp * tv
        dx, dy = _rotate(qu / um, qv / um, psi)
        line_um = (sf.z_px - (sf.nx * dx + sf.ny * dy)) * um
        depth_um = self._depth_px(sf, st, dx, dy) * um
        sel = (np.hypot(qu, qv) <= r_um - rad) & (depth_um >= rad) & (line_um < self._layer_um)
        ii, jj, qu, qv, rad, depth_um = ii[sel], jj[sel], qu[sel], qv[sel], rad[sel], depth_um[sel]
        if self._jitter_um > 0 and len(ii):
            # Jitter fading with depth: triangular, rms the jitter amplitude at the top.
            hf = _site_hash(ii, jj, np.uint64(frame_key) ^ key)
            fade = np.minimum(np.maximum(1.0 - depth_um / self._layer_um, 0.0), 1.0)
            jit = fade * (self._jitter_um * math.sqrt(6.0))
            qu = qu + jit * (_field(hf, 0) + _field(hf, 1) - 1.0)
            qv = qv + jit * (_field(hf, 2) + _field(hf, 3) - 1.0)
        dx, dy = _rotate(qu / um, qv / um, psi)
        return dx + ox, dy + oy, rad

    def _profile(self, index: int, gen: int) -> _Profile:
        p = self._profiles.get((index, gen))
        if p is None:
            cfg = self.config
            p = _Profile(
                _key(self.seed, index, gen, 0x9F),
                cfg.roughness_fraction * self._d_um,
                cfg.roughness_correlation_fraction * self._d_um,
            )
            self._profiles[(index, gen)] = p
        return p

    # ---------------------------------------------------------------- layers

    def _surfaces(
        self, statics: list[_DrumStatic | None], ws: WorldState, frame_key: int
    ) -> list[_Surface | None]:
        """Every drum's rough free surface, coverage map and (sedimenting) front ramp.

        The coverage near all the surfaces is evaluated in one call.
        """
        out: list[_Surface | None] = []
        bands: list[tuple[_Surface, FloatArray, IntArray]] = []
        depths: list[FloatArray] = []
        normals: list[tuple[FloatArray, FloatArray]] = []
        for st in statics:
            if st is None:
                out.append(None)
                continue
            sf, depth, near = self._surface(st, ws, frame_key)
            bands.append((sf, sf.surface, near))
            depths.append(depth.ravel())
            normals.append((np.full(depth.size, sf.nx), np.full(depth.size, sf.ny)))
            out.append(sf)
        if bands:
            cov = halfplane_coverage(
                np.concatenate(depths),
                np.concatenate([n[0] for n in normals]),
                np.concatenate([n[1] for n in normals]),
                self._psf_px,
            )
            pos = 0
            for sf, step, near in bands:
                n = near.size
                step[near, np.arange(near.shape[1])[np.newaxis, :]] = cov[pos : pos + n].reshape(
                    near.shape
                )
                pos += n
                if sf.chord.axis == "rows":
                    sf.surface = step.T
        return out

    def _surface(
        self, st: _DrumStatic, ws: WorldState, frame_key: int
    ) -> tuple[_Surface, FloatArray, IntArray]:
        """One drum's surface with its 0/1 coverage map (transposed for a surface in rows),
        and the depths (px) of the pixels near it, at indices ``near`` of that map; see
        :func:`_edge_band`."""
        i = st.geom.index
        cfg = self.config
        pile_formed = ws.phase[i] == "pile"
        if pile_formed:
            theta_img = float(ws.theta_deg[i]) + self.roll_deg
            z_m = self.world.chord_height_m
        else:
            theta_img = self.roll_deg
            z_m = float(ws.sediment_height_m[i])
        beta = math.radians(theta_img)
        sb, cb = math.sin(beta), math.cos(beta)
        nx, ny = -sb, -cb  # surface normal, pointing out of the pile
        tx, ty = cb, -sb  # chord direction
        r_px = st.geom.radius_px
        z = z_m / self.px_size_m
        half = math.sqrt(max(r_px**2 - z**2, 0.0))
        mx_c, my_c = z * nx, z * ny  # chord mid-point relative to the centre
        axis: Literal["columns", "rows"] = "columns" if abs(cb) >= abs(sb) else "rows"
        if axis == "columns":
            coord = st.dx1
            s_k = (coord - mx_c) / tx
        else:
            coord = st.dy1
            s_k = (coord - my_c) / ty
        # Roughness (normal offset, px): static profile advected by the flow, plus jitter.
        gen = int(ws.generation[i])
        disp_um = -self._flow_gain_um * float(ws.flow_rad[i]) if pile_formed else 0.0
        s_um = s_k * self.um_per_px
        k, phase, amp = self._profile(i, gen).modes(disp_um)
        if self._jitter_um > 0:
            jp = _Profile(frame_key ^ (i + 1), self._jitter_um, 0.5 * self._d_um, n_modes=24)
            kj, pj, aj = jp.modes()
            k, phase, amp = (
                np.concatenate([k, kj]),
                np.concatenate([phase, pj]),
                np.concatenate([amp, aj]),
            )
        rough = np.cos(np.multiply.outer(s_um, k) + phase) @ (amp / self.um_per_px)
        full = np.flatnonzero(np.abs(s_k) < half)
        central = np.flatnonzero(np.abs(s_k) <= cfg.fit_window_fraction * half)
        rough = _project_out_lines(rough, coord, full, central)
        # Depth below the surface, px: z + rough − (nx dx + ny dy), linear along each line.
        if axis == "columns":
            step, near, depth = _edge_band(
                z + rough - nx * st.dx1, -ny, st.dy1, nx, ny, self._psf_px
            )
        else:
            step, near, depth = _edge_band(
                z + rough - ny * st.dy1, -nx, st.dx1, nx, ny, self._psf_px
            )
        front: FloatArray | None = None
        if not pile_formed:
            rr = math.radians(self.roll_deg)
            gnx, gny = -math.sin(rr), -math.cos(rr)
            zf = float(ws.front_height_m[i]) / self.px_size_m
            w = max(cfg.front_width_m / self.px_size_m, 1.0)
            height = gnx * st.dx1[np.newaxis, :] + gny * st.dy1[:, np.newaxis]
            front = np.clip(0.5 + (zf - height) / w, 0.0, 1.0)
        cx, cy = st.geom.centre_x_px, st.geom.centre_y_px
        chord = ChordGeometry(
            index=i,
            theta_image_deg=theta_img,
            x_a=cx + mx_c - half * tx,
            y_a=cy + my_c - half * ty,
            x_b=cx + mx_c + half * tx,
            y_b=cy + my_c + half * ty,
            length_px=2.0 * half,
            axis=axis,
            settled=pile_formed,
        )
        sf = _Surface(chord, z, nx, ny, rough, step, front, full, central, disp_um)
        return sf, depth, near

    def _layers(self, st: _DrumStatic, sf: _Surface) -> DrumLayers:
        pile = st.disc * sf.surface
        haze = np.zeros_like(pile) if sf.front is None else st.disc * sf.front * (1.0 - sf.surface)
        return DrumLayers(
            index=st.geom.index,
            x0=st.xs.start if st.xs.start is not None else 0,
            y0=st.ys.start if st.ys.start is not None else 0,
            disc=st.disc,
            ring=st.outer - st.disc,
            surface=sf.surface,
            pile=pile,
            haze=haze,
            chord=sf.chord,
            fit_full=sf.full,
            fit_central=sf.central,
        )

    def layers(self, t_s: float | None = None, seq: int = 0) -> tuple[DrumLayers | None, ...]:
        """Coverage maps of every drum at ``t_s`` (None for a drum outside the frame).

        They are the maps :meth:`render` uses for the same ``t_s`` and ``seq`` (the top
        beads' jitter depends on both).
        """
        with self._lock:
            ws = self.world.state(t_s)
            statics = self._statics(ws.stage_angle_deg)
            fk = _key(self.seed, _time_bits(ws.t_s), seq)
            return tuple(
                None if st is None or sf is None else self._layers(st, sf)
                for st, sf in zip(statics, self._surfaces(statics, ws, fk), strict=True)
            )

    def chords(self, t_s: float | None = None) -> tuple[ChordGeometry | None, ...]:
        """Ideal chord of every drum at ``t_s`` (None for a drum outside the frame)."""
        return tuple(None if lay is None else lay.chord for lay in self.layers(t_s))

    # ---------------------------------------------------------------- render

    def render(
        self,
        t_s: float | None = None,
        *,
        shutter_s: float | None = None,
        iso: int | None = None,
        f_number: float | None = None,
        seq: int = 0,
    ) -> NDArray[np.uint8]:
        """The greyscale frame (H, W) uint8 at ``t_s`` for the given exposure settings.

        Deterministic for (seed, t_s, seq, settings); ``None`` settings are the reference.
        Thread-safe (renders are serialised).
        """
        with self._lock:
            return self._render(t_s, shutter_s, iso, f_number, seq)

    def _render(
        self,
        t_s: float | None,
        shutter_s: float | None,
        iso: int | None,
        f_number: float | None,
        seq: int,
    ) -> NDArray[np.uint8]:
        cfg = self.config
        ws = self.world.state(t_s)
        gain = self.exposure_factor(shutter_s, iso, f_number) * cfg.fluid_level_dn
        frame_key = _key(self.seed, _time_bits(ws.t_s), seq)
        frame = np.multiply.outer(
            (self._fy * (gain * cfg.pdms_level)).astype(np.float32), self._fx.astype(np.float32)
        )
        statics = self._statics(ws.stage_angle_deg)
        rng = np.random.default_rng(frame_key)
        psi = math.radians(ws.stage_angle_deg + self.roll_deg)
        # Pass 1: surfaces, the fixed texture, the flowing layer's beads (and the fixed
        # beads that crossed into or out of it since the last frame).
        work: list[tuple[_DrumStatic, _Surface, _FixedTexture, int]] = []
        shapes: list[tuple[int, int]] = []
        changes: list[tuple[_FixedTexture, int, _Change]] = []
        bx: list[FloatArray] = []
        by: list[FloatArray] = []
        br: list[FloatArray] = []
        bs: list[FloatArray] = []
        bslot: list[IntArray] = []
        for st, sf in zip(statics, self._surfaces(statics, ws, frame_key), strict=True):
            if st is None or sf is None:
                continue
            fixed, change = self._fixed_texture(st, ws, sf, psi)
            x, y, r = self._frame_beads(st, ws, sf, psi, frame_key)
            batch = [(x, y, r, np.ones(len(x)))]
            if change is not None:
                changes.append((fixed, len(shapes) + 1, change))
                batch.append((change.x, change.y, change.rad, change.sign))
            work.append((st, sf, fixed, len(shapes)))
            for x, y, r, sign in batch:
                bx.append(x)
                by.append(y)
                br.append(r)
                bs.append(sign)
                bslot.append(np.full(len(x), len(shapes), dtype=np.int64))
                shapes.append(st.disc.shape)
        # Pass 2: those beads of every drum at once.
        maps: list[FloatArray] = []
        if shapes:
            maps = self._splat(
                shapes,
                np.concatenate(bslot),
                np.concatenate(bx),
                np.concatenate(by),
                np.concatenate(br),
                np.concatenate(bs),
            )
        for fixed, slot, change in changes:
            fixed.image += maps[slot]
            fixed.member = change.member
        # Pass 3: transmission, illumination, exposure.
        tile = self._noise
        for st, sf, fixed, slot in work:
            roi = st.base + sf.surface * st.pile_gain + st.illum * (fixed.image + maps[slot])
            if sf.front is not None:
                haze = st.disc * sf.front * (1.0 - sf.surface)
                h, wd = st.disc.shape
                oy = int(rng.integers(0, tile.shape[0] - h + 1)) if tile.shape[0] > h else 0
                ox = int(rng.integers(0, tile.shape[1] - wd + 1)) if tile.shape[1] > wd else 0
                speckle = tile[oy : oy + h, ox : ox + wd]
                if speckle.shape != roi.shape:
                    speckle = np.resize(speckle, roi.shape)
                roi = roi + st.illum * haze * (
                    cfg.haze_speckle * speckle.astype(np.float64) - cfg.haze_opacity
                )
            frame[st.ys, st.xs] = (gain * roi).astype(np.float32)
        sigma = cfg.noise_sigma_dn * math.sqrt(
            (cfg.reference_iso if iso is None else iso) / cfg.reference_iso
        )
        if sigma > 0:
            self._add_noise(frame, rng, sigma)
        np.add(frame, 0.5, out=frame)
        np.clip(frame, 0.0, 255.0, out=frame)
        return frame.astype(np.uint8)

    def _add_noise(self, frame: F32Array, rng: np.random.Generator, sigma: float) -> None:
        """Add noise from the pre-generated tile, in blocks at random offsets."""
        tile = self._noise
        t = tile.shape[0]
        b = t // 2
        h, w = frame.shape
        sig = np.float32(sigma)
        for y in range(0, h, b):
            for x in range(0, w, b):
                bh, bw = min(b, h - y), min(b, w - x)
                oy = int(rng.integers(0, t - bh + 1))
                ox = int(rng.integers(0, t - bw + 1))
                frame[y : y + bh, x : x + bw] += sig * tile[oy : oy + bh, ox : ox + bw]
