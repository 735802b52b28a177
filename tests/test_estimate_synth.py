"""An independent synthetic drum-image generator for the estimator tests, and its own checks.

It follows the prototype set-up of the angle spec (§B3) and shares no code with
``labctl.estimate`` or the simulators: a disc with a dark rim ring in uniform PDMS, a pile
beyond a straight chord with a correlated rough surface, grain texture, "saltating" grains
above the surface, an optional bubble, a multiplicative illumination gradient, 4×
supersampling with area averaging, Gaussian blur, pixel noise, uint8 quantisation and
optionally JPEG compression. Looks can be changed freely (inverted contrast, grain size,
wall thickness) so the estimator is exercised on images its author's renderer never made.

Truth: the rough surface is detrended so that its least-squares line over the central 70 %
of the chord is exactly the requested chord (angle ``theta_deg``, positive rising to the
right of the image, image y down; offset along the downward normal).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from scipy import ndimage


@dataclass(frozen=True)
class Look:
    """How the drums look. Grey levels 0–255, lengths in output pixels."""

    fluid: float = 200.0
    pile: float = 80.0
    ring: float = 45.0
    pdms: float = 125.0
    wall_px: float = 3.0
    texture_std: float = 22.0
    grain_px: float = 2.5
    roughness_px: float = 1.0
    roughness_corr_px: float = 2.5
    saltating: int = 25
    gradient: float = 0.10
    gradient_dir_deg: float = 30.0
    blur_px: float = 1.0
    noise: float = 6.0
    jpeg_quality: int | None = None
    supersample: int = 4


@dataclass(frozen=True)
class Drum:
    """One drum: centre (x, y) px, cavity radius px, surface angle, chord offset.

    ``offset`` is the chord's distance from the centre along the downward normal as a
    fraction of the radius (0: half full, positive: less than half). ``phase`` is ``"pile"``,
    ``"suspension"`` (uniform haze) or ``"front"`` (clear fluid over a diffuse settling
    front at the chord, no pile). ``bubble`` is (along-chord u, across v, radius), as
    fractions of the radius, relative to the chord foot point.
    """

    cx: float
    cy: float
    radius: float = 125.0
    theta_deg: float = 0.0
    offset: float = 0.0
    phase: str = "pile"
    bubble: tuple[float, float, float] | None = None


@dataclass
class Rendered:
    image: NDArray[np.uint8]
    drums: list[Drum] = field(default_factory=list)


def _rough_profile(
    rng: np.random.Generator, n: int, step: float, look: Look
) -> NDArray[np.float64]:
    white = rng.standard_normal(n)
    h = np.asarray(
        ndimage.gaussian_filter1d(white, look.roughness_corr_px / step, mode="wrap"), dtype=float
    )
    sd = float(h.std())
    return h * (look.roughness_px / sd) if sd > 0 else h


def _render_drum(
    canvas: NDArray[np.float64], d: Drum, look: Look, rng: np.random.Generator
) -> None:
    """Draw one drum into the output-resolution ``canvas`` (in place), supersampled."""
    s = look.supersample
    r = d.radius
    reach = r + look.wall_px + 4.0
    h_img, w_img = canvas.shape
    x0 = max(0, math.floor(d.cx - reach))
    x1 = min(w_img, math.ceil(d.cx + reach) + 1)
    y0 = max(0, math.floor(d.cy - reach))
    y1 = min(h_img, math.ceil(d.cy + reach) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    ny, nx = (y1 - y0) * s, (x1 - x0) * s
    xs = x0 + (np.arange(nx) + 0.5) / s - 0.5
    ys = y0 + (np.arange(ny) + 0.5) / s - 0.5
    gx, gy = np.meshgrid(xs - d.cx, ys - d.cy)
    rho = np.hypot(gx, gy)
    th = math.radians(d.theta_deg)
    tx, ty = math.cos(th), -math.sin(th)
    nx_, ny_ = math.sin(th), math.cos(th)
    u = gx * tx + gy * ty
    v = gx * nx_ + gy * ny_
    cavity = rho < r
    ring = (rho >= r) & (rho < r + look.wall_px)
    out = np.full(gx.shape, look.pdms)
    out[ring] = look.ring
    out[cavity] = look.fluid
    dist = d.offset * r
    half_chord = math.sqrt(max(r * r - dist * dist, 1.0))
    if d.phase == "pile":
        step = 0.25
        u_grid = np.arange(-r - 2, r + 2, step)
        h = _rough_profile(rng, u_grid.size, step, look) if look.roughness_px > 0 else 0 * u_grid
        win = np.abs(u_grid) <= 0.7 * half_chord
        coef = np.polyfit(u_grid[win], h[win], 1)
        h = h - np.polyval(coef, u_grid)
        surf = dist + np.interp(u, u_grid, h)
        pile = cavity & (v > surf)
        texture = rng.standard_normal(gx.shape)
        texture = ndimage.gaussian_filter(texture, look.grain_px * s / 2.0)
        sd = float(texture.std())
        texture *= look.texture_std / sd if sd > 0 else 0.0
        out[pile] = look.pile + texture[pile]
        for _ in range(look.saltating):
            gu = rng.uniform(-0.8, 0.8) * half_chord
            gv = dist + float(np.interp(gu, u_grid, h)) - rng.uniform(1.5, 12.0)
            gr = look.grain_px / 2.0
            grain = cavity & ((u - gu) ** 2 + (v - gv) ** 2 < gr * gr)
            out[grain] = look.pile
    elif d.phase == "suspension":
        haze = rng.standard_normal(gx.shape)
        haze = ndimage.gaussian_filter(haze, 0.5 * s)
        haze *= 0.4 * look.texture_std / max(float(haze.std()), 1e-9)
        mid = 0.5 * (look.fluid + look.pile)
        out[cavity] = mid + haze[cavity]
    elif d.phase == "front":
        width = 0.15 * r
        mix = 0.5 * (1 + np.tanh((v - dist) / width))
        mid = 0.5 * (look.fluid + look.pile)
        out[cavity] = (look.fluid + (mid - look.fluid) * mix)[cavity]
    else:
        raise ValueError(d.phase)
    if d.bubble is not None:
        bu, bv, br = (q * r for q in d.bubble)
        bv += dist
        rb = np.hypot(u - bu, v - bv)
        inside = cavity & (rb < br)
        edge = cavity & (rb >= br - 1.5) & (rb < br)
        out[inside] = min(255.0, look.fluid + 30.0)
        out[edge] = look.ring
    small = out.reshape(y1 - y0, s, x1 - x0, s).mean(axis=(1, 3))
    # Only the drum's own disc (plus wall) replaces the canvas, so tiles may overlap.
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disc = np.hypot(xx - d.cx, yy - d.cy) < r + look.wall_px + 2.0
    canvas[y0:y1, x0:x1][disc] = small[disc]


def render(
    shape: tuple[int, int], drums: list[Drum], look: Look | None = None, seed: int = 0
) -> Rendered:
    """Render ``drums`` into an (H, W) uint8 image with ``look``; reproducible by ``seed``."""
    look = look or Look()
    rng = np.random.default_rng(seed)
    h, w = shape
    canvas = np.full((h, w), look.pdms, dtype=np.float64)
    for d in drums:
        _render_drum(canvas, d, look, rng)
    if look.gradient:
        yy, xx = np.mgrid[0:h, 0:w]
        g = math.radians(look.gradient_dir_deg)
        proj = ((xx - w / 2) * math.cos(g) + (yy - h / 2) * math.sin(g)) / (0.5 * math.hypot(w, h))
        canvas *= 1.0 + look.gradient * proj
    if look.blur_px > 0:
        canvas = ndimage.gaussian_filter(canvas, look.blur_px)
    canvas += rng.normal(0.0, look.noise, canvas.shape)
    img = np.clip(np.rint(canvas), 0, 255).astype(np.uint8)
    if look.jpeg_quality is not None:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=look.jpeg_quality)
        with Image.open(io.BytesIO(buf.getvalue())) as im:
            img = np.asarray(im.convert("L"), dtype=np.uint8)
    return Rendered(img, list(drums))


def scaled_look(radius: float, **changes: object) -> Look:
    """The nominal look with its lengths scaled from a 125-px drum to ``radius``."""
    f = radius / 125.0
    base = Look(
        wall_px=max(1.0, 3.0 * f),
        grain_px=max(0.8, 2.5 * f),
        roughness_px=1.0 * f,
        roughness_corr_px=max(1.0, 2.5 * f),
        blur_px=max(0.5, 1.0 * f),
    )
    return replace(base, **changes)  # type: ignore[arg-type]


def tile(
    theta_deg: float = 20.0,
    *,
    look: Look | None = None,
    seed: int = 0,
    size: int = 300,
    radius: float = 125.0,
    dx: float = 0.0,
    dy: float = 0.0,
    **drum: object,
) -> Rendered:
    """A single drum centred (plus ``dx``, ``dy``) in a ``size`` × ``size`` tile."""
    d = Drum(size / 2 - 0.5 + dx, size / 2 - 0.5 + dy, radius, theta_deg, **drum)  # type: ignore[arg-type]
    return render((size, size), [d], look, seed)


def grid_frame(
    shape: tuple[int, int] = (1000, 1500),
    *,
    radius: float = 32.0,
    thetas: list[float] | None = None,
    look: Look | None = None,
    seed: int = 0,
    stage_deg: float = 0.0,
    axis: tuple[float, float] | None = None,
    jitter_px: float = 0.0,
) -> Rendered:
    """Twelve drums on a 4 × 3 grid, turned by ``stage_deg`` about ``axis`` (CCW on screen).

    The piles turn with the drums: each surface angle is ``thetas[i] + stage_deg``. The
    default look has a milder texture (10 grey levels) than the tiles': these frames
    exercise tracking and the roll at drums of 64 px, below the D7100's 1/3 scale, and
    their θ should come out ``ok`` (σθ within ``MAX_SIGMA_DEG``).
    """
    h, w = shape
    axis = axis or ((w - 1) / 2, (h - 1) / 2)
    rng = np.random.default_rng(1000 + seed)
    thetas = thetas if thetas is not None else list(rng.uniform(-8, 8, 12))
    phi = math.radians(stage_deg)
    drums = []
    k = 0
    for row in range(3):
        for col in range(4):
            x = w * (col + 0.5) / 4 + jitter_px * rng.uniform(-1, 1)
            y = h * (row + 0.5) / 3 + jitter_px * rng.uniform(-1, 1)
            dx, dy = x - axis[0], y - axis[1]
            xr = axis[0] + dx * math.cos(phi) + dy * math.sin(phi)
            yr = axis[1] - dx * math.sin(phi) + dy * math.cos(phi)
            drums.append(Drum(xr, yr, radius, thetas[k] + stage_deg, offset=0.1))
            k += 1
    return render(shape, drums, look or scaled_look(radius, saltating=0, texture_std=10.0), seed)


# --- the generator's own checks --------------------------------------------------------


def test_pile_area_matches_chord_geometry() -> None:
    """The rendered pile's area fraction equals the circular-segment formula."""
    look = Look(
        texture_std=0.0,
        roughness_px=0.0,
        saltating=0,
        gradient=0.0,
        noise=0.0,
        blur_px=0.0,
        ring=125.0,
    )
    out = tile(30.0, look=look, offset=0.3)
    img = out.image.astype(float)
    r = 125.0
    yy, xx = np.mgrid[0:300, 0:300]
    inside = np.hypot(xx - 149.5, yy - 149.5) < r - 2
    frac_dark = float(((200 - img[inside]) / 120).clip(0, 1).mean())
    a = 0.3 * r / (r - 2)
    expected = (math.acos(a) - a * math.sqrt(1 - a * a)) / math.pi
    assert abs(frac_dark - expected) < 0.01


def test_sign_convention_of_generator() -> None:
    """θ > 0 rises to the right: the surface is higher (smaller y) at the right of the drum."""
    look = Look(texture_std=0.0, roughness_px=0.0, saltating=0, gradient=0.0, noise=0.0)
    img = tile(20.0, look=look).image.astype(float)
    col_l, col_r = img[:, 100], img[:, 200]
    y_l = int(np.argmax(col_l[60:240] < 140)) + 60
    y_r = int(np.argmax(col_r[60:240] < 140)) + 60
    expected = 100 * math.tan(math.radians(20.0))
    assert abs((y_l - y_r) - expected) < 2.0
