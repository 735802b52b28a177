"""The run's θ meter: overlays beside the journal, and a drum map from the protocol."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_estimate_synth import grid_frame

from drivers.camera import Frame
from labctl.errors import UserError
from labctl.estimate import DrumTracker
from labctl.estimate.drummap import save_drum_map
from labctl.estimate_meter import (
    OVERLAY_EVERY_S,
    OVERLAY_LATEST,
    OVERLAY_WIDTH_PX,
    OVERLAY_ZERO,
    EstimateMeter,
)
from labctl.protocol import load_protocol

PROTOCOL = Path(__file__).resolve().parents[1] / "labctl" / "protocols" / "silica-2.68um.toml"


def _frame(img: np.ndarray, time_s: float) -> Frame:
    return Frame(raw=b"", time_s=time_s, seq=0, pixels=img, stage_angle_deg=0.0)


def test_zero_and_latest_overlays_beside_the_journal(tmp_path: Path) -> None:
    meter = EstimateMeter(load_protocol(PROTOCOL).protocol)
    meter.overlay_dir = tmp_path
    now = [100.0]
    meter.overlay_clock = lambda: now[0]
    meter.calibrate(_frame(grid_frame(thetas=[0.3] * 12, seed=1).image, 0.0), 0.0)
    zero = tmp_path / OVERLAY_ZERO
    assert zero.is_file() and not (tmp_path / OVERLAY_LATEST).exists()
    tilted = grid_frame(thetas=[6.3] * 12, seed=2).image
    meter.measure(_frame(tilted, 1.0), 0.0)
    latest = tmp_path / OVERLAY_LATEST
    first = latest.stat().st_mtime_ns
    with Image.open(latest) as im:
        assert im.format == "PNG" and im.size[0] == min(OVERLAY_WIDTH_PX, tilted.shape[1])
    # Not rewritten within OVERLAY_EVERY_S of real time; rewritten after it.
    now[0] += 0.5 * OVERLAY_EVERY_S
    meter.measure(_frame(tilted, 2.0), 0.0)
    assert latest.stat().st_mtime_ns == first
    latest.unlink()
    now[0] += 0.5 * OVERLAY_EVERY_S
    meter.measure(_frame(tilted, 3.0), 0.0)
    assert latest.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [OVERLAY_LATEST, OVERLAY_ZERO]


def test_protocol_drum_map_replaces_the_search(tmp_path: Path) -> None:
    """The map's drums and numbering hold, even where the frame shows other drums."""
    made = DrumTracker()
    made.detect(grid_frame(thetas=[0.3] * 12, seed=3).image)
    drum_map = tmp_path / "drums.json"
    save_drum_map(drum_map, made)
    data = json.loads(drum_map.read_text())
    data["drums"] = data["drums"][:5]  # only five of the twelve drums, renumbered
    for k, d in enumerate(data["drums"]):
        d["index"] = 4 - k
    drum_map.write_text(json.dumps(data))
    p = load_protocol(PROTOCOL, [f'estimation.drum_map="{drum_map}"']).protocol
    meter = EstimateMeter(p)
    cal = meter.calibrate(_frame(grid_frame(thetas=[0.3] * 12, seed=4).image, 0.0), 0.0)
    assert cal.drums_found == 5
    for k, d in enumerate(data["drums"]):
        assert np.allclose(cal.centers_px[4 - k], d["center_px"], atol=0.5)
    reading = meter.measure(_frame(grid_frame(thetas=[5.3] * 12, seed=5).image, 2.0), 0.0)
    assert reading.quality[:5] == ("ok",) * 5 and set(reading.quality[5:]) == {"missing"}
    assert np.all(np.abs(reading.theta_deg[:5] - 5.0) < 0.35)


def test_bad_protocol_drum_map_is_a_user_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    p = load_protocol(PROTOCOL, [f'estimation.drum_map="{bad}"']).protocol
    with pytest.raises(UserError, match=r"^estimation.drum_map: .*bad.json: not a drum map"):
        EstimateMeter(p)
