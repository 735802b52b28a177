"""A whole simulated experiment through the real driver libraries.

pipython ↔ pty ↔ the C-867 emulator, python-gphoto2 ↔ libgphoto2's virtual camera ↔ the
renderer, all on one scaled clock; the run file must record what the real libraries
reported.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from labctl.cli import main
from labctl.store import open_run
from simulators.vcamera import vcamera_unavailable_reason

ROOT = Path(__file__).resolve().parents[1]

# Skipped without the virtual camera, a failure when it is required (CI; see conftest).
pytestmark = pytest.mark.environment(vcamera_unavailable_reason())


def test_run_through_the_drivers(tmp_path: Path) -> None:
    out = io.StringIO()
    code = main(
        [
            "run",
            str(ROOT / "protocols" / "silica-2.68um.toml"),
            "--sim",
            "--through-drivers",
            "--time-scale",
            "50",
            "--out",
            str(tmp_path),
            "--set",
            "sediment.duration_s=120",
            "--set",
            "record.frames=30",
            "--set",
            "record.duration_s=900",
            "--set",
            "record.min_interval_s=2",
        ],
        out=out,
    )
    text = out.getvalue()
    assert code == 0, text
    assert "through the real drivers" in text.splitlines()[0]
    (path,) = tmp_path.glob("*.h5")
    with open_run(path) as run:
        assert run.status == "completed"
        # Identities as pipython and python-gphoto2 reported them.
        assert "C-867" in run.stage_identity["model"]
        assert run.stage_identity["stage"].startswith("M-660")
        assert run.camera_identity["model"] == "Nikon DSC D750"
        assert run.camera_identity["backend"].startswith("gphoto2")
        (av,) = run.avalanches
        assert av.n_frames == 30
        assert av.theta_true_deg is not None
        err = av.theta_deg - av.theta_true_deg
        good = np.isfinite(err)
        assert good.mean() > 0.95
        assert float(np.sqrt(np.mean(err[good] ** 2))) < 0.3
        # The tilt went over the wire: the stage log shows the move to +15°.
        assert av.stage_position_deg[-1] - av.stage_position_deg[0] == pytest.approx(15.0)
        assert run.provenance["rig"] == "through-drivers"
        # The gphoto2 backend's own events and counters are in the run's events.
        messages = [e.message for e in run.events]
        assert any(m.startswith("camera session_recycled: ") for m in messages), messages
        (counters,) = [m for m in messages if m.startswith("counters: ")]
        assert "sessions_opened=" in counters and "frames=" in counters
