"""Drum maps: where the drums of a sample are (centres, radii, camera roll), as a JSON file.

A drum map is what :meth:`labctl.estimate.DrumTracker.export_calibration` returns, written
as JSON::

    {"version": 1, "image_shape_px": [H, W], "stage_angle_deg": φ or null,
     "window_fraction": 0.7, "axis_px": [x, y] or null,
     "drums": [{"index": 0, "center_px": [x, y], "radius_px": r, "rim_radius_px": r_rim,
                "rim_edge_width_px": w or null, "stage_angle_deg": φ or null}, ...],
     "roll": null or {"mode": "global" | "per_drum", "global_deg": ..., ...}}

Pixels are those of the frames the map was made on; angles are degrees. The index of a
drum is its number in every output (the map fixes the numbering of a sample's drums
across runs). ``labctl estimate --write-drums MAP IMAGE`` makes one, ``labctl estimate
--drums MAP`` and the protocol's ``estimation.drum_map`` use one instead of finding the
drums (for a sample where automatic finding fails, edit the centres and radii by hand).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from labctl.estimate.tracker import DrumTracker


def save_drum_map(path: str | os.PathLike[str], tracker: DrumTracker) -> Path:
    """Write the tracker's drums (and roll, if calibrated) to ``path`` as a drum map."""
    target = Path(path)
    text = json.dumps(tracker.export_calibration(), indent=2) + "\n"
    target.write_text(text, encoding="utf-8")
    return target


def load_drum_map(path: str | os.PathLike[str], **tracker_options: Any) -> DrumTracker:
    """A tracker set up with the drums of the map at ``path``; no drum search is needed.

    Raises ``ValueError`` with one line ``PATH: reason`` if the file cannot be read or is
    not a drum map.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: no such drum map") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: cannot read drum map: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not a drum map: JSON error at line {exc.lineno}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: not a drum map: expected a JSON object")
    try:
        tracker = DrumTracker.from_calibration(data, **tracker_options)
    except ValueError as exc:
        raise ValueError(f"{p}: not a drum map: {exc}") from None
    if not tracker.drums:
        raise ValueError(f"{p}: the drum map holds no drums")
    return tracker
