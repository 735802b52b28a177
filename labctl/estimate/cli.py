"""``labctl estimate IMAGE... [--json] [--zero IMAGE] [--overlay DIR] [--drums MAP]
[--write-drums MAP]``: θ of every drum in drum photos.

:func:`run` is the whole command; the application's argument parser only forwards to it.
Any image Pillow reads works (JPEG, PNG, TIFF, colour or grey). With ``--zero`` the camera
roll is learned first on a photo of the flat pile and subtracted from every angle; a drum
of a later photo takes the roll of the calibrated drum at the same place (within one
radius), or the global roll.

Output: a table, or with ``--json`` a list with one object per image::

    [{"image": path, "drums": [{"index": k, "center_px": [x, y], "radius_px": r,
      "theta_deg": θ or null, "sigma_deg": σ or null, "quality": "..."}]}]

``--overlay DIR`` writes ``DIR/<image name>.overlay.png`` per image: drum circles coloured
by quality, the fitted surface over the fitted part of the chord, θ ± σ and the quality.

``--write-drums MAP`` saves the drums found (on the ``--zero`` image if given, else on the
first image; with the roll when ``--zero`` is given) as a drum map, a JSON file
(:mod:`labctl.estimate.drummap`); ``--drums MAP`` measures the drums of a map instead of
finding them, numbered as in the map.

An image that cannot be read gives one line ``FILE: cannot read image: reason`` and exit
status 1, and nothing is measured.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from labctl.estimate.image import check_image
from labctl.estimate.tracker import DrumEstimate, DrumTracker, estimate_frame


def load_image(path: str) -> NDArray[np.uint8]:
    """Greyscale (H, W) uint8 pixels of an image file; ``OSError``/``ValueError`` if unreadable."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = 200_000_000  # a 6000 × 4000 frame is 24 MP; refuse only absurd files
    with Image.open(path) as img:
        img.load()
        grey = img.convert("L") if img.mode != "L" else img
        return np.asarray(grey, dtype=np.uint8)


def _read_all(paths: list[str], out: TextIO) -> dict[str, NDArray[np.uint8]] | None:
    images: dict[str, NDArray[np.uint8]] = {}
    ok = True
    for p in paths:
        if p in images:
            continue
        try:
            images[p] = load_image(p)
        except FileNotFoundError:
            out.write(f"{p}: cannot read image: no such file\n")
            ok = False
        except IsADirectoryError:
            out.write(f"{p}: cannot read image: is a directory\n")
            ok = False
        except PermissionError:
            out.write(f"{p}: cannot read image: permission denied\n")
            ok = False
        except Exception as exc:  # Pillow raises many types for corrupt or odd files
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            out.write(f"{p}: cannot read image: {reason}\n")
            ok = False
        else:
            try:
                check_image(images[p])
            except ValueError as exc:
                out.write(f"{p}: cannot read image: {exc}\n")
                del images[p]
                ok = False
    return images if ok else None


def _fmt(v: float | None, spec: str) -> str:
    return "—" if v is None or not math.isfinite(v) else format(v, spec)


def _table(results: list[tuple[str, list[DrumEstimate]]], roll_note: str) -> str:
    lines = []
    if roll_note:
        lines.append(roll_note)
    header = f"{'image':<28} {'drum':>4} {'x_px':>9} {'y_px':>9} {'r_px':>7} "
    header += f"{'theta_deg':>10} {'sigma_deg':>9}  quality"
    lines.append(header)
    for path, drums in results:
        name = path if len(path) <= 28 else "…" + path[-27:]
        if not drums:
            lines.append(f"{name:<28} {'':>4} no drums found")
        for d in drums:
            lines.append(
                f"{name:<28} {d.index:>4} {d.center_px[0]:>9.2f} {d.center_px[1]:>9.2f} "
                f"{d.radius_px:>7.2f} {_fmt(d.theta_deg, '10.3f'):>10} "
                f"{_fmt(d.sigma_deg, '9.3f'):>9}  {d.quality}"
            )
    return "\n".join(lines) + "\n"


def run(
    images: list[str],
    as_json: bool,
    zero: str | None,
    out: TextIO,
    overlay_dir: str | None = None,
    drums_map: str | None = None,
    write_drums: str | None = None,
) -> int:
    """Measure θ in every image; print a table or JSON to ``out``; return the exit status.

    With ``overlay_dir`` every image also gets ``DIR/<image name>.overlay.png``: the drum
    circles, fitted surfaces, θ and quality per drum (:mod:`labctl.estimate.overlay`).
    ``drums_map`` measures the drums of that drum map (:mod:`labctl.estimate.drummap`)
    instead of finding them; ``write_drums`` saves the drums found (on the ``zero`` image
    if given, else on the first image), with the roll if ``zero`` is given, as a drum map,
    and measures every image with them.
    """
    paths = list(images) + ([zero] if zero is not None else [])
    if not images:
        out.write("estimate: no image given\n")
        return 2
    tracker: DrumTracker | None = None
    if drums_map is not None:
        from labctl.estimate.drummap import load_drum_map

        try:
            tracker = load_drum_map(drums_map)
        except ValueError as exc:
            out.write(f"{exc}\n")
            return 1
    loaded = _read_all(paths, out)
    if loaded is None:
        return 1
    roll_note = ""
    if zero is not None:
        tracker = tracker or DrumTracker()
        try:
            cal = tracker.calibrate_roll(loaded[zero])
        except ValueError as exc:
            out.write(f"{zero}: cannot calibrate the roll: {exc}\n")
            return 1
        roll_note = (
            f"roll from {zero}: {cal.global_deg:+.3f}° ± {cal.global_sigma_deg:.3f}° "
            f"({cal.mode}, χ² = {cal.chi2:.1f} for {cal.dof} dof)"
        )
    if write_drums is not None:
        from labctl.estimate.drummap import save_drum_map

        tracker = tracker or DrumTracker()
        if not tracker.drums:
            tracker.detect(loaded[images[0]])
        try:
            save_drum_map(write_drums, tracker)
        except OSError as exc:
            out.write(f"{write_drums}: cannot write drum map: {exc.strerror or exc}\n")
            return 1
    # With a drum map (given or written) every image is measured on its drums, numbered
    # as in the map; otherwise each image is searched on its own.
    fixed = tracker if tracker is not None and (drums_map or write_drums) else None
    results: list[tuple[str, list[DrumEstimate]]] = []
    for p in images:
        if fixed is not None:
            try:
                drums = list(fixed.measure(loaded[p]).drums)
            except ValueError as exc:
                out.write(f"{p}: {exc}\n")
                return 1
        else:
            drums = list(estimate_frame(loaded[p]).drums)
            if tracker is not None and tracker.roll is not None:
                drums = [_apply_roll(d, tracker) for d in drums]
        results.append((p, drums))
        if overlay_dir is not None:
            from labctl.estimate.overlay import draw_overlay, write_overlay

            target = Path(overlay_dir) / (Path(p).name + ".overlay.png")
            try:
                write_overlay(target, draw_overlay(loaded[p], drums))
            except OSError as exc:
                out.write(f"{target}: cannot write overlay: {exc.strerror or exc}\n")
                return 1
    if as_json:
        payload: list[dict[str, Any]] = [
            {
                "image": p,
                "drums": [
                    {
                        "index": d.index,
                        "center_px": [d.center_px[0], d.center_px[1]],
                        "radius_px": d.radius_px,
                        "theta_deg": d.theta_deg,
                        "sigma_deg": d.sigma_deg,
                        "quality": d.quality,
                    }
                    for d in drums
                ],
            }
            for p, drums in results
        ]
        out.write(json.dumps(payload, indent=2) + "\n")
    else:
        out.write(_table(results, roll_note))
    return 0


def _apply_roll(d: DrumEstimate, tracker: DrumTracker) -> DrumEstimate:
    """Subtract the roll of the calibrated drum at the same place (or the global roll)."""
    if d.theta_image_deg is None:
        return d
    roll = tracker.roll
    assert roll is not None
    offset = roll.global_deg
    if roll.mode == "per_drum":
        best, best_dist = None, math.inf
        for tr in tracker.drums:
            if tr.center_px is None:
                continue
            dist = math.hypot(tr.center_px[0] - d.center_px[0], tr.center_px[1] - d.center_px[1])
            if dist < best_dist:
                best, best_dist = tr.index, dist
        if best is not None and best_dist <= d.radius_px:
            offset = roll.offset_for(best)
    return DrumEstimate(
        index=d.index,
        center_px=d.center_px,
        radius_px=d.radius_px,
        theta_deg=d.theta_image_deg - offset,
        sigma_deg=d.sigma_deg,
        quality=d.quality,
        theta_image_deg=d.theta_image_deg,
        reason=d.reason,
        offset_px=d.offset_px,
    )
