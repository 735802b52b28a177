"""Accuracy and speed of the live θ estimator, side by side with a Canny + Hough baseline.

Run from the repository root, on an otherwise idle core::

    python benchmarks/estimate.py            # everything (about two minutes)
    python benchmarks/estimate.py --quick    # fewer angles and frames
    python benchmarks/estimate.py --speed    # only the speed section
    python benchmarks/estimate.py --styles   # only the adversarial style table

Accuracy is measured on the simulated micrographs (``simulators.render``, the world's true
θ plus the camera roll is the truth of the image angle) at the renderer's default 1/4
scale, at the 1/3 scale of the shipped simulated lab (2000 × 1333) and at full
resolution, θ from −50° to 50° over several seeds (the drums of a frame measured
together, as the tracker does; ms/drum is that frame's time per drum); and on the
independent generator of the tests (spec §B3 tiles: clean, nominal, hard). The baseline is
what a user would write with scikit-image: the same drum circles, Canny edges inside the
drum, then the strongest straight line of ``hough_line`` at 0.1° steps.

Speed is frames per second of ``DrumTracker.measure`` on a decoded frame with 12 drums in
steady state (after the drums were found: stage at rest, no re-detection), single-threaded,
at the renderer's default scale (1500 × 1000, drums 64 px across; target ≤ 10 ms per frame),
at 6000 × 4000 (target ≥ 10 frames/s) and at 1920 × 1080, and at 6000 × 4000 from the
camera's JPEG bytes, grey and colour (decoding included); the best of several rounds is
printed, being the least disturbed by other work on the machine. Targets are printed,
never asserted. scikit-image is only needed here (the ``bench`` extra); labctl never
imports it.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, cast  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from labctl.clock import VirtualClock  # noqa: E402
from labctl.estimate import (  # noqa: E402
    DrumCircle,
    DrumEstimate,
    DrumSpec,
    DrumTracker,
    find_drums,
    measure_surface,
    measure_surfaces,
)
from simulators.kinematics import AxisKinematics  # noqa: E402
from simulators.render import RenderConfig, Renderer  # noqa: E402
from simulators.world import SampleConfig, World  # noqa: E402

TARGET_RMS_DEG = 0.05
TARGET_BIAS_DEG = 0.01
TARGET_FPS = 10.0
#: Steady-state time per frame at the default render scale (1500 × 1000, 12 drums), ms.
TARGET_MS_DEFAULT = 10.0


def baseline_theta(img: NDArray[np.uint8], drum: DrumCircle) -> float | None:
    """Canny + Hough line angle of one drum's surface (image convention), degrees."""
    from skimage import feature, transform

    canny = cast(Callable[..., Any], feature.canny)
    hough_line = cast(Callable[..., Any], transform.hough_line)
    hough_line_peaks = cast(Callable[..., Any], transform.hough_line_peaks)

    cx, cy = drum.center_px
    r = drum.radius_px
    x0, y0 = max(0, math.floor(cx - r)), max(0, math.floor(cy - r))
    x1, y1 = min(img.shape[1], math.ceil(cx + r) + 1), min(img.shape[0], math.ceil(cy + r) + 1)
    roi = img[y0:y1, x0:x1].astype(np.float64)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inner = np.hypot(xx - cx, yy - cy) < 0.85 * r
    # Smoothing at about the bead scale (7 px beads at full resolution), as one would tune it.
    edges = canny(roi, sigma=max(1.5, r / 25.0), mask=inner)
    if edges.sum() < 10:
        return None
    angles = np.deg2rad(np.arange(-90.0, 90.0, 0.1))
    acc, ang, dist = hough_line(edges, theta=angles)
    _, peak_ang, _ = hough_line_peaks(acc, ang, dist, num_peaks=1)
    if len(peak_ang) == 0:
        return None
    a = float(peak_ang[0])
    dx, dy = -math.sin(a), math.cos(a)  # direction of x cos a + y sin a = ρ
    if dx < 0 or (dx == 0 and dy > 0):
        dx, dy = -dx, -dy
    theta = -math.degrees(math.atan2(dy, dx))
    return theta - 180.0 if theta > 90.0 else theta


def render_frame(theta_deg: float, scale: float, seed: int) -> tuple[NDArray[np.uint8], Any]:
    clock = VirtualClock()
    axis = AxisKinematics(clock, position_deg=0.0)
    world = World(SampleConfig(initial_theta_deg=theta_deg), axis, clock, seed=seed)
    r = Renderer(world, RenderConfig(scale=scale))
    return r.render(0.0), r


def _stats(errs: list[float]) -> tuple[float, float, float, int]:
    e = np.asarray(errs, dtype=np.float64)
    if e.size == 0:
        return math.nan, math.nan, math.nan, 0
    return float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.max(np.abs(e))), e.size


def accuracy_render(scale: float, thetas: list[float], seeds: list[int]) -> None:
    ours: list[float] = []
    base: list[float] = []
    missed = 0
    no_theta = 0
    t_ours = t_base = 0.0
    n_drums = 0
    for seed in seeds:
        for theta in thetas:
            img, r = render_frame(theta, scale, seed)
            truth = r.theta_image_deg(0.0)
            geo = r.geometry(0.0)
            drums = find_drums(img)
            missed += sum(
                1
                for g in geo
                if g.in_frame
                and not any(
                    math.hypot(d.center_px[0] - g.centre_x_px, d.center_px[1] - g.centre_y_px)
                    < 0.5 * g.radius_px
                    for d in drums
                )
            )
            # All drums of the frame in one call, as the tracker measures them.
            specs = [
                DrumSpec(d.center_px, d.radius_px, d.rim_radius_px, d.edge_width_px) for d in drums
            ]
            t0 = time.perf_counter()
            fits = measure_surfaces(img, specs)
            t_ours += time.perf_counter() - t0
            for d, fit in zip(drums, fits, strict=True):
                g = min(
                    geo,
                    key=lambda g: math.hypot(
                        d.center_px[0] - g.centre_x_px, d.center_px[1] - g.centre_y_px
                    ),
                )
                n_drums += 1
                t1 = time.perf_counter()
                b = baseline_theta(img, d)
                t_base += time.perf_counter() - t1
                if fit.theta_image_deg is None:
                    no_theta += 1
                else:
                    ours.append(fit.theta_image_deg - float(truth[g.index]))
                if b is not None:
                    base.append(b - float(truth[g.index]))
    h, w = img.shape
    print(
        f"\nrendered frames {w} × {h} (scale {scale}), θ {thetas[0]:+.0f}…{thetas[-1]:+.0f}°, "
        f"seeds {seeds}: {n_drums} drum-frames, missed {missed}, no θ {no_theta}"
    )
    print(f"  {'method':<28} {'RMS °':>8} {'bias °':>8} {'max °':>8} {'n':>5} {'ms/drum':>8}")
    for name, errs, t in (
        ("labctl.estimate", ours, t_ours),
        ("skimage Canny + Hough 0.1°", base, t_base),
    ):
        rms, bias, mx, n = _stats(errs)
        ms = 1e3 * t / max(n_drums, 1)
        print(f"  {name:<28} {rms:8.4f} {bias:+8.4f} {mx:8.3f} {n:5d} {ms:8.2f}")
    rms, bias, _, _ = _stats(ours)
    verdict = "meets" if rms <= TARGET_RMS_DEG and abs(bias) <= TARGET_BIAS_DEG else "misses"
    print(f"  target RMS ≤ {TARGET_RMS_DEG}°, |bias| ≤ {TARGET_BIAS_DEG}°: {verdict}")


def accuracy_synth(n: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_estimate_synth import Look, tile

    scenarios = {
        "clean": Look(noise=2.0, roughness_px=0.0, saltating=0, gradient=0.0, texture_std=0.0),
        "nominal": Look(),
        "hard": Look(noise=15.0, blur_px=2.0, roughness_px=2.0, saltating=80, gradient=0.2),
    }
    print(f"\nindependent generator, spec §B3 tiles (250 px drum), {n} drums each")
    print(f"  {'scenario':<10} {'method':<28} {'RMS °':>8} {'bias °':>8} {'given':>6}")
    rng = np.random.default_rng(7)
    for name, look in scenarios.items():
        ours: list[float] = []
        base: list[float] = []
        for k in range(n):
            theta = float(rng.uniform(-45, 45))
            dx, dy = (float(v) for v in rng.uniform(-3, 3, 2))
            out = tile(theta, look=look, seed=k, dx=dx, dy=dy, offset=float(rng.uniform(-0.3, 0.3)))
            drums = find_drums(out.image)
            if not drums:
                continue
            d = drums[0]
            fit = measure_surface(
                out.image,
                d.center_px,
                d.radius_px,
                rim_radius_px=d.rim_radius_px,
                rim_edge_width_px=d.edge_width_px,
            )
            if fit.theta_image_deg is not None:
                ours.append(fit.theta_image_deg - theta)
            b = baseline_theta(out.image, d)
            if b is not None:
                base.append(b - theta)
        for label, errs in (("labctl.estimate", ours), ("skimage Canny + Hough 0.1°", base)):
            rms, bias, _, cnt = _stats(errs)
            print(f"  {name:<10} {label:<28} {rms:8.4f} {bias:+8.4f} {cnt:>3}/{n}")


def accuracy_styles(seeds: int) -> None:
    """The adversarial styles of ``tests/test_estimate_scenes.py`` at 3000 × 2000, 12 drums.

    Per style: drums measured ``ok`` of those a person would measure (a pile wholly in the
    frame), how many more came with a θ flagged ``poor_fit``, RMS and max |error| of the
    ``ok`` ones, RMS of error/σ over every drum with a θ, drums cut by the frame edge
    given an ``ok`` θ (must be 0), frames/s from the JPEG bytes (decoding included, the
    drums known: a run's steady state), and the Canny + Hough baseline's RMS and max on
    the same drums.
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_estimate_scenes import STYLES, style_frame

    from drivers.camera import decode_image

    print(f"\nadversarial scenes, 3000 × 2000, 12 drums, {seeds} frames per style")
    head = (
        f"  {'style':<15} {'ok':>7} {'+poor':>5} {'+none':>5} {'RMS °':>7} {'max °':>6} "
        f"{'all °':>6} {'err/σ':>6} {'cut ok':>6} {'fps':>5} | {'Hough RMS':>9} {'max °':>6}"
    )
    print(head)
    for name in STYLES:
        ok_err: list[float] = []
        all_err: list[float] = []
        z: list[float] = []
        base: list[float] = []
        n_meas = n_poor = n_none = cut_ok = 0
        n_truth = 0
        t_frame = math.inf
        for seed in range(seeds):
            sc = style_frame(name, seed)
            raw = sc.jpeg
            assert raw is not None
            tracker = DrumTracker()
            tracker.measure(decode_image(raw), stage_angle_deg=0.0)  # finds the drums
            for _ in range(2):
                t0 = time.perf_counter()
                est = tracker.measure(decode_image(raw), stage_angle_deg=0.0)
                t_frame = min(t_frame, time.perf_counter() - t0)
            img = decode_image(raw)
            for t in sc.drums:
                near = [
                    d
                    for d in est.drums
                    if math.hypot(d.center_px[0] - t.cx, d.center_px[1] - t.cy) < 0.5 * t.radius
                ]
                n_truth += t.measurable
                if not near:
                    n_none += t.measurable
                    continue
                d = near[0]
                if not t.measurable:
                    cut_ok += d.quality == "ok"
                    continue
                if d.theta_deg is not None and d.sigma_deg:
                    z.append((d.theta_deg - t.theta_deg) / d.sigma_deg)
                if d.theta_deg is not None:
                    all_err.append(d.theta_deg - t.theta_deg)
                if d.quality == "ok" and d.theta_deg is not None:
                    n_meas += 1
                    ok_err.append(d.theta_deg - t.theta_deg)
                elif d.theta_deg is not None:
                    n_poor += 1
                else:
                    n_none += 1
                circle = DrumCircle(d.center_px, d.radius_px, d.radius_px, 0.0, 1.0, True)
                b = baseline_theta(img, circle)
                if b is not None:
                    base.append(b - t.theta_deg)
        rms, _, mx, _ = _stats(ok_err)
        arms, _, _, _ = _stats(all_err)
        brms, _, bmx, _ = _stats(base)
        zr = float(np.sqrt(np.mean(np.square(z)))) if z else math.nan
        print(
            f"  {name:<15} {n_meas:>3}/{n_truth:<3} {n_poor:>5} {n_none:>5} {rms:7.3f} {mx:6.3f} "
            f"{arms:6.3f} {zr:6.2f} {cut_ok:>6} {1 / t_frame:5.1f} | {brms:9.3f} {bmx:6.2f}"
        )


def scene_estimates(scene: Any) -> list[tuple[Any, DrumEstimate | None]]:
    """Each truth drum of a test scene with the tracker's estimate of it (``None``: no drum
    found within half a radius of it), measured from the scene's JPEG bytes."""
    from drivers.camera import decode_image

    assert scene.jpeg is not None
    est = DrumTracker().measure(decode_image(scene.jpeg), stage_angle_deg=0.0)
    out: list[tuple[Any, DrumEstimate | None]] = []
    for t in scene.drums:
        near = [
            d
            for d in est.drums
            if math.hypot(d.center_px[0] - t.cx, d.center_px[1] - t.cy) < 0.5 * t.radius
        ]
        out.append((t, near[0] if near else None))
    return out


def accuracy_limits(seeds: int) -> None:
    """What limits the style table: the sharp and defocus styles with one thing removed.

    The same scenes (same drums, surfaces and noise) with the pile's bead texture at 0,
    10 and 20 (the styles') grey levels σ, its grain (bead) size halved and doubled, and
    without the saltating grains above the surface. Texture at the surface and grains just
    above it move the edge the estimator sees the way a rougher surface would, so the error
    follows them; RMS is over every drum given a θ (``ok`` or ``poor_fit``).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from dataclasses import replace

    from test_estimate_scenes import STYLES, style_frame

    print(f"\nwhat limits accuracy, 3000 × 2000, {seeds} frames each")
    print(
        f"  {'style':<8} {'texture σ':>9} {'grain px':>8} {'saltating':>9} {'ok':>7} "
        f"{'RMS °':>7} {'max °':>6}"
    )
    rows = [
        ("sharp", 20.0, 3.0, 6),
        ("sharp", 10.0, 3.0, 6),
        ("sharp", 0.0, 3.0, 6),
        ("sharp", 20.0, 1.5, 6),
        ("sharp", 20.0, 6.0, 6),
        ("sharp", 20.0, 3.0, 0),
        ("sharp", 0.0, 3.0, 0),
        ("defocus", 20.0, 3.0, 6),
        ("defocus", 0.0, 3.0, 6),
        ("defocus", 20.0, 3.0, 0),
        ("defocus", 0.0, 3.0, 0),
    ]
    for style, tex, grain, salt in rows:
        errs: list[float] = []
        n_ok = n_truth = 0
        spoil = replace(STYLES[style], texture=tex, grain_px=grain, saltating=salt)
        for seed in range(seeds):
            for t, d in scene_estimates(style_frame(spoil, seed)):
                n_truth += 1
                if d is not None and d.theta_deg is not None:
                    errs.append(d.theta_deg - t.theta_deg)
                    n_ok += d.quality == "ok"
        rms, _, mx, _ = _stats(errs)
        print(
            f"  {style:<8} {tex:9.0f} {grain:8.1f} {salt:9d} {n_ok:>3}/{n_truth:<3} "
            f"{rms:7.3f} {mx:6.3f}"
        )


def camera_jpegs(img: NDArray[np.uint8], quality: int = 95) -> list[tuple[str, bytes]]:
    """The frame as the cameras deliver it, at fine quality: the grey JPEG of the simulated
    camera, and a colour one as the D7100 writes it (YCbCr with the chroma subsampled 4:2:2,
    the grey scene under a slight warm tint)."""
    import io

    from PIL import Image

    from simulators.sim_camera import encode_jpeg

    tint = np.array([1.04, 1.0, 0.93], dtype=np.float32)
    rgb = np.clip(img[:, :, None] * tint + 0.5, 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality, subsampling="4:2:2")
    return [("grey", encode_jpeg(img, quality)), ("colour 4:2:2", buf.getvalue())]


def huffman_only_s(raw: bytes) -> float:
    """Seconds to decode ``raw`` at 1/8 scale: libjpeg still Huffman-decodes every
    coefficient of the frame, so no exact decode of the whole frame is faster."""
    import io

    from PIL import Image

    t0 = time.perf_counter()
    with Image.open(io.BytesIO(raw)) as im:
        im.draft("L", (im.size[0] // 8, im.size[1] // 8))
        im.load()
    return time.perf_counter() - t0


def focus_sweep(seeds: int) -> None:
    """The sharp style defocused step by step (blur σ in px at 3000 px width, as a focus
    drift goes): drums ``ok``, their RMS and max |error|, and how many ``ok`` are off by
    more than 0.3°."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_estimate_scenes import STYLES, style_frame

    print(f"\nfocus drift, sharp style, 3000 × 2000, {seeds} frames each")
    print(f"  {'blur px':>7} {'ok':>7} {'RMS °':>7} {'max °':>6} {'> 0.3°':>6}")
    for blur in (0.6, 0.8, 1.0, 1.2, 1.5, 1.7, 2.0, 2.5):
        errs: list[float] = []
        n_truth = 0
        for seed in range(seeds):
            for t, d in scene_estimates(style_frame(STYLES["sharp"], seed, blur_px=blur)):
                n_truth += 1
                if d is not None and d.quality == "ok" and d.theta_deg is not None:
                    errs.append(d.theta_deg - t.theta_deg)
        rms, _, mx, n = _stats(errs)
        wrong = sum(abs(e) > 0.3 for e in errs)
        print(f"  {blur:7.1f} {n:>3}/{n_truth:<3} {rms:7.3f} {mx:6.3f} {wrong:>6}")


def speed_jpeg(frames: int) -> None:
    """Frames/s at 6000 × 4000 as the camera delivers them: JPEG bytes in, θ out.

    Each frame is a new :class:`Frame` holding only the camera's bytes; decode is its
    ``pixels`` (Pillow: a colour JPEG decoded to its luma only), θ the tracker's
    steady-state ``measure`` of it. The best of ``frames`` frames is printed, and beside
    the decode the Huffman decoding alone it contains (the floor of any exact decode).
    """
    from drivers.camera import Frame

    img = render_frame(3.0, 1.0, 1)[0]
    for name, raw in camera_jpegs(img):
        tracker = DrumTracker()
        tracker.measure(Frame(raw=raw, time_s=0.0, seq=0), stage_angle_deg=0.0)
        t_dec = t_all = t_huff = math.inf
        for k in range(frames):
            t0 = time.perf_counter()
            frame = Frame(raw=raw, time_s=float(k), seq=k + 1)
            frame.pixels  # noqa: B018 (the decode, timed on its own)
            t1 = time.perf_counter()
            tracker.measure(frame, stage_angle_deg=0.0)
            t2 = time.perf_counter()
            t_dec, t_all = min(t_dec, t1 - t0), min(t_all, t2 - t0)
            t_huff = min(t_huff, huffman_only_s(raw))
        verdict = "meets" if 1 / t_all >= TARGET_FPS else "misses"
        print(
            f"  6000 × 4000 {name} JPEG ({len(raw) / 1e6:.1f} MB, quality 95): decode "
            f"{1e3 * t_dec:.0f} ms (Huffman alone {1e3 * t_huff:.0f}) + θ "
            f"{1e3 * (t_all - t_dec):.0f} ms = {1 / t_all:.1f} frames/s "
            f"({verdict} ≥ {TARGET_FPS:.0f})"
        )


def speed(
    make: Callable[[], NDArray[np.uint8]], frames: int, target_fps: float, *, rounds: int = 5
) -> None:
    """Steady-state frames/s of ``DrumTracker.measure`` on the frame ``make`` returns."""
    img = make()
    tracker = DrumTracker()
    t0 = time.perf_counter()
    first = tracker.measure(img, stage_angle_deg=0.0)
    t_detect = time.perf_counter() - t0
    t_frame = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(frames):
            est = tracker.measure(img, stage_angle_deg=0.0)
        t_frame = min(t_frame, (time.perf_counter() - t0) / frames)
    drums = list(find_drums(img))
    t0 = time.perf_counter()
    for d in drums:
        baseline_theta(img, d)
    t_base = time.perf_counter() - t0
    h, w = img.shape
    ok = sum(q == "ok" for q in est.qualities())
    verdict = "meets" if 1 / t_frame >= target_fps else "misses"
    print(
        f"  {w} × {h}: {len(first.drums)} drums ({ok} ok); first frame with "
        f"detection {1e3 * t_detect:6.0f} ms; steady {1e3 * t_frame:5.1f} ms/frame = "
        f"{1 / t_frame:6.1f} frames/s ({verdict} ≥ {target_fps:.0f}); "
        f"baseline (Hough only) {1 / t_base:5.2f} frames/s"
    )


def speed_all(quick: bool) -> None:
    print("\nspeed, one core, decoded frame, 12 drums (steady state: no stage move)")
    speed(lambda: render_frame(3.0, 0.25, 1)[0], 20 if quick else 50, 1e3 / TARGET_MS_DEFAULT)
    speed(lambda: render_frame(3.0, 1.0, 1)[0], 5 if quick else 15, TARGET_FPS)

    def hd() -> NDArray[np.uint8]:
        img, _ = render_frame(3.0, 0.32, 1)  # 1920 × 1280, drums 82 px across
        return np.ascontiguousarray(img[100:1180])

    speed(hd, 10 if quick else 30, TARGET_FPS)
    speed_jpeg(3 if quick else 8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer angles, seeds and frames")
    ap.add_argument("--speed", action="store_true", help="only the speed section")
    ap.add_argument("--styles", action="store_true", help="only the adversarial style table")
    args = ap.parse_args()
    quick = args.quick
    if args.styles:
        accuracy_styles(1 if quick else 5)
        accuracy_limits(1 if quick else 3)
        focus_sweep(1 if quick else 5)
        return
    if not args.speed:
        thetas = (
            [-50.0, -25.0, 0.0, 25.0, 50.0] if quick else [float(t) for t in range(-50, 51, 10)]
        )
        accuracy_render(0.25, thetas, [1] if quick else [1, 2, 3])
        # The scale of the shipped simulated lab (labctl/labs/sim.toml): 2000 × 1333 px.
        accuracy_render(1 / 3, thetas, [1] if quick else [1, 2, 3])
        accuracy_render(
            1.0,
            [-50.0, -20.0, 0.0, 20.0, 50.0] if not quick else [-20.0, 20.0],
            [1] if quick else [1, 2],
        )
        accuracy_synth(8 if quick else 30)
        accuracy_styles(1 if quick else 5)
        accuracy_limits(1 if quick else 3)
        focus_sweep(1 if quick else 5)
    speed_all(quick)


if __name__ == "__main__":
    main()
