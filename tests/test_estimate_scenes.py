"""Adversarial drum scenes for the estimator: whole frames of 12 drums, spoiled on purpose.

The scenes are drawn by the independent generator of ``test_estimate_synth`` (no code of
``labctl.estimate`` or of the simulators' renderer), then spoiled the way real microscope
frames over two days are: defocus (more blur, more noise), low contrast between fluid and
pile, inverted polarity (dark fluid, bright pile), a colour tint saved as a colour JPEG,
vignetting and a strong illumination gradient, dust on the optics (soft dark spots over
drums and PDMS alike), air bubbles in the fluid, drums cut by the image edges, JPEG
re-encoding, and a slow focus drift over a sequence of frames.

:func:`style_frame` gives one frame of a named style with its truth; :data:`STYLES` lists
the styles. The benchmark (``benchmarks/estimate.py``) prints the full table at
3000 × 2000; the tests use the same styles at a smaller size where the property allows.

Truth per drum: its centre and cavity radius, θ (image angle, positive rising to the
right; the least-squares line of the rough surface over the central 70 % of the chord is
exactly this chord), and whether a person would measure it (``measurable``: a pile whose
cavity lies wholly in the frame). A drum cut by the frame edge must come back
``out_of_frame``, never with a wrong θ.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from scipy import ndimage
from test_estimate_synth import Drum, Look, render

#: Drum cavity radius at 3000 × 2000 (255 px across at 6000 px), px.
RADIUS_3000 = 63.75


@dataclass(frozen=True)
class TruthDrum:
    """One drum of a scene: centre (x, y) px, cavity radius px, θ in degrees (image angle),
    whether a person would measure it (a pile wholly in the frame)."""

    cx: float
    cy: float
    radius: float
    theta_deg: float
    measurable: bool


@dataclass(frozen=True)
class Scene:
    """A frame (grey (H, W) or colour (H, W, 3) uint8), how it is delivered (``jpeg``:
    the bytes a camera would send, or ``None`` for raw pixels) and its drums."""

    image: NDArray[np.uint8]
    drums: tuple[TruthDrum, ...]
    jpeg: bytes | None = None


@dataclass(frozen=True)
class Spoil:
    """How a style spoils the clean scene. Lengths in pixels of a 3000-px-wide frame
    (scaled with the frame), levels 0–255.

    ``blur_px`` Gaussian defocus σ; ``noise`` pixel noise σ; ``fluid``/``pile`` the phase
    levels; ``texture`` grain texture σ; ``grain_px`` its grain (bead) size (3 px: a
    2.4 µm bead at 1.27 px/µm, the 100 µm drum 127 px across); ``invert``: dark fluid,
    bright pile (and PDMS and wall swapped accordingly); ``tint`` RGB gains (a colour
    frame); ``vignette`` darkening at the corners (share); ``gradient`` linear illumination ± share;
    ``saltating`` dark grains just above each surface (1.5–12 px);
    ``dust`` soft dark spots on the optics; ``bubbles`` drums with an air bubble in the
    fluid; ``cut``: the grid shifted so the outer drums leave the frame; ``jpeg_quality``
    re-encoding quality (``None``: raw pixels).
    """

    blur_px: float = 0.6
    noise: float = 4.0
    fluid: float = 200.0
    pile: float = 80.0
    texture: float = 20.0
    grain_px: float = 3.0
    saltating: int = 6
    invert: bool = False
    tint: tuple[float, float, float] | None = None
    vignette: float = 0.0
    gradient: float = 0.05
    dust: int = 0
    bubbles: int = 0
    cut: bool = False
    jpeg_quality: int | None = 92


STYLES: dict[str, Spoil] = {
    "sharp": Spoil(),
    "colour JPEG": Spoil(tint=(1.0, 0.86, 0.62), jpeg_quality=85),
    "inverted": Spoil(invert=True),
    "low contrast": Spoil(fluid=150.0, pile=118.0, texture=8.0),
    "uneven light": Spoil(vignette=0.45, gradient=0.25),
    "dust + bubbles": Spoil(dust=40, bubbles=6),
    "edge cuts": Spoil(cut=True),
    "defocus": Spoil(blur_px=2.5, noise=6.0),
    "heavy defocus": Spoil(blur_px=5.0, noise=6.0),
}


def _grid(
    shape: tuple[int, int], radius: float, rng: np.random.Generator, cut: bool
) -> list[tuple[float, float]]:
    h, w = shape
    centres = []
    for row in range(3):
        for col in range(4):
            x = w * (col + 0.5) / 4 + rng.uniform(-0.05, 0.05) * w / 4
            y = h * (row + 0.5) / 3 + rng.uniform(-0.05, 0.05) * h / 3
            centres.append((x, y))
    if cut:
        # The whole grid moved so that the left column and the top row are cut by the edges.
        dx = -(w / 8) + 0.45 * radius
        dy = -(h / 6) + 0.35 * radius
        centres = [(x + dx, y + dy) for x, y in centres]
    return centres


def _measurable(cx: float, cy: float, r: float, shape: tuple[int, int]) -> bool:
    """The cavity lies within the image's pixels (their outer edges at −0.5 and W − 0.5)."""
    h, w = shape
    return cx - r >= -0.5 and cy - r >= -0.5 and cx + r <= w - 0.5 and cy + r <= h - 0.5


def _dust(img: NDArray[np.float64], n: int, scale: float, rng: np.random.Generator) -> None:
    """Soft dark spots (out-of-focus dust on the optics) multiplied into ``img``."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        s = rng.uniform(3.0, 14.0) * scale
        depth = rng.uniform(0.08, 0.3)
        x0, x1 = max(0, int(x - 4 * s)), min(w, int(x + 4 * s) + 1)
        y0, y1 = max(0, int(y - 4 * s)), min(h, int(y + 4 * s) + 1)
        d2 = (xx[y0:y1, x0:x1] - x) ** 2 + (yy[y0:y1, x0:x1] - y) ** 2
        img[y0:y1, x0:x1] *= 1.0 - depth * np.exp(-0.5 * d2 / (s * s))


def _encode(img: NDArray[np.uint8], quality: int) -> tuple[bytes, NDArray[np.uint8]]:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=quality)
    raw = buf.getvalue()
    with Image.open(io.BytesIO(raw)) as im:
        return raw, np.asarray(im, dtype=np.uint8)


def style_frame(
    style: str | Spoil,
    seed: int,
    *,
    shape: tuple[int, int] = (2000, 3000),
    blur_px: float | None = None,
) -> Scene:
    """One frame of ``style`` (a name of :data:`STYLES` or a :class:`Spoil`), 12 drums.

    ``shape`` is (H, W); lengths of the style scale with W / 3000. ``blur_px`` overrides
    the style's defocus (for a focus drift). θ per drum is uniform in ±40°, the chord
    offset in ±0.3 radius; everything is reproducible from ``seed``.
    """
    sp = STYLES[style] if isinstance(style, str) else style
    if blur_px is not None:
        sp = replace(sp, blur_px=blur_px)
    h, w = shape
    f = w / 3000.0
    radius = RADIUS_3000 * f
    rng = np.random.default_rng(seed)
    centres = _grid(shape, radius, rng, sp.cut)
    thetas = rng.uniform(-40.0, 40.0, len(centres))
    offsets = rng.uniform(-0.3, 0.3, len(centres))
    with_bubble = set(rng.choice(len(centres), size=min(sp.bubbles, len(centres)), replace=False))
    fluid, pile, ring, pdms = sp.fluid, sp.pile, 0.25 * sp.pile, 0.5 * (sp.fluid + sp.pile) + 10
    if sp.invert:
        fluid, pile = sp.pile - 10.0, sp.fluid
        ring, pdms = 0.5 * (fluid + pile) + 35.0, 0.5 * (fluid + pile) - 5.0
    look = Look(
        fluid=fluid,
        pile=pile,
        ring=ring,
        pdms=pdms,
        wall_px=max(1.0, 2.0 * f),
        texture_std=sp.texture,
        grain_px=max(1.0, sp.grain_px * f),
        roughness_px=0.3 * f,
        roughness_corr_px=max(0.5, 2.0 * f),
        saltating=sp.saltating,
        gradient=0.0,
        blur_px=0.0,
        noise=0.0,
        supersample=3,
    )
    drums = []
    for k, ((cx, cy), th, off) in enumerate(zip(centres, thetas, offsets, strict=True)):
        bubble = None
        if k in with_bubble:
            # An air bubble in the fluid, well above the surface, 8–14 % of the radius.
            # (along the chord, across it from the chord, radius) as shares of the radius:
            # midway between the chord and the top of the cavity.
            size = float(rng.uniform(0.08, 0.14))
            bubble = (float(rng.uniform(-0.4, 0.4)), -0.5 * (1.0 + float(off)), size)
        drums.append(Drum(cx, cy, radius, float(th), offset=float(off), bubble=bubble))
    img = render(shape, drums, look, seed).image.astype(np.float64)
    if sp.gradient:
        yy, xx = np.mgrid[0:h, 0:w]
        g = math.radians(float(rng.uniform(0.0, 360.0)))
        proj = ((xx - w / 2) * math.cos(g) + (yy - h / 2) * math.sin(g)) / (0.5 * math.hypot(w, h))
        img *= 1.0 + sp.gradient * proj
    if sp.vignette:
        yy, xx = np.mgrid[0:h, 0:w]
        q = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img *= 1.0 - sp.vignette * q
    if sp.dust:
        _dust(img, sp.dust, f, rng)
    if sp.blur_px > 0:
        img = ndimage.gaussian_filter(img, sp.blur_px * f)
    truth = tuple(
        TruthDrum(d.cx, d.cy, d.radius, d.theta_deg, _measurable(d.cx, d.cy, d.radius, shape))
        for d in drums
    )
    if sp.tint is not None:
        rgb = img[:, :, None] * np.array(sp.tint)[None, None, :]
        rgb += rng.normal(0.0, sp.noise, rgb.shape)
        out = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    else:
        out = np.clip(np.rint(img + rng.normal(0.0, sp.noise, img.shape)), 0, 255).astype(np.uint8)
    raw = None
    if sp.jpeg_quality is not None:
        raw, out = _encode(out, sp.jpeg_quality)
    return Scene(out, truth, raw)


def focus_drift(
    n_frames: int, seed: int, *, shape: tuple[int, int] = (2000, 3000)
) -> list[tuple[Scene, float]]:
    """A run's frames while the focus drifts: the same drums and piles, blur σ growing
    linearly from 0.6 to 4 px (at 3000 px width), fresh noise each frame; (scene, blur)."""
    out = []
    for k in range(n_frames):
        blur = 0.6 + (4.0 - 0.6) * k / max(1, n_frames - 1)
        sc = style_frame(replace(STYLES["sharp"], noise=5.0), seed, shape=shape, blur_px=blur)
        out.append((sc, blur))
    return out


# --- the generator's own checks --------------------------------------------------------


def test_styles_are_reproducible_and_distinct() -> None:
    a = style_frame("sharp", 3, shape=(1000, 1500))
    b = style_frame("sharp", 3, shape=(1000, 1500))
    c = style_frame("defocus", 3, shape=(1000, 1500))
    assert np.array_equal(a.image, b.image)
    assert [d.theta_deg for d in a.drums] == [d.theta_deg for d in c.drums]

    # Defocus spreads the thin dark wall: its dip below the PDMS level gets shallower.
    def dip(sc: Scene) -> float:
        d = sc.drums[5]
        ang = np.linspace(0.0, 2 * math.pi, 360, endpoint=False)
        rr = d.radius + np.arange(-1.0, 6.0, 0.25)
        xs = d.cx + np.cos(ang)[:, None] * rr[None, :]
        ys = d.cy + np.sin(ang)[:, None] * rr[None, :]
        grey = sc.image.astype(float).mean(axis=2) if sc.image.ndim == 3 else sc.image
        prof = np.median(ndimage.map_coordinates(grey.astype(float), [ys, xs], order=1), axis=0)
        return float(prof[-1] - prof.min())

    assert dip(c) < 0.6 * dip(a)


def test_inverted_style_has_dark_fluid_and_edge_cuts_leave_the_frame() -> None:
    sc = style_frame("inverted", 1, shape=(400, 600))
    d = sc.drums[5]
    x, y, r = round(d.cx), round(d.cy), d.radius
    # The fluid (the side against gravity, up the image) is darker than the pile below.
    th = math.radians(d.theta_deg)
    up = sc.image[round(y - 0.8 * r * math.cos(th)), round(x - 0.8 * r * math.sin(th))]
    down = sc.image[round(y + 0.8 * r * math.cos(th)), round(x + 0.8 * r * math.sin(th))]
    assert int(up) + 40 < int(down)
    cut = style_frame("edge cuts", 1, shape=(400, 600))
    assert sum(not t.measurable for t in cut.drums) >= 4
    assert all(t.measurable for t in sc.drums)


def test_colour_style_is_a_colour_jpeg() -> None:
    sc = style_frame("colour JPEG", 2, shape=(400, 600))
    assert sc.image.ndim == 3 and sc.jpeg is not None and sc.jpeg[:2] == b"\xff\xd8"
    means = sc.image.reshape(-1, 3).mean(axis=0)
    assert means[0] > means[1] > means[2]
