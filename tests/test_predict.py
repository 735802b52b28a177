"""labctl predict and the physics warnings of validate and plan."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from labctl.cli import main
from labctl.predict import FLAT_DEG, design_warnings, predict
from labctl.protocol import load_protocol, pile_model

ROOT = Path(__file__).resolve().parents[1]
NACL = str(ROOT / "protocols" / "silica-2.36um-nacl.toml")
LOW_PE = str(ROOT / "protocols" / "silica-1.55um.toml")


def test_nacl_tilts_above_its_theta_c() -> None:
    p = load_protocol(NACL).protocol
    assert p.theta_c_deg == 15.0 and p.tilt.angles_deg == [30.0]
    assert not design_warnings(p)


def test_a_tilt_not_above_theta_c_is_warned_by_validate_and_plan() -> None:
    sets = ["--set", "tilt.theta_start_deg=15.0"]
    out = io.StringIO()
    assert main(["validate", NACL, *sets], out) == 0
    lines = out.getvalue().splitlines()
    assert lines[0].endswith(")") and "valid" in lines[0]
    assert lines[1].startswith(f"{NACL}: warning: tilt.theta_start_deg: 15°")
    assert "lower bound" in lines[1]
    out = io.StringIO()
    assert main(["validate", "--json", NACL, *sets], out) == 0
    (doc,) = json.loads(out.getvalue())
    assert doc["valid"] and "lower bound" in doc["warnings"][0]
    out = io.StringIO()
    assert main(["plan", NACL, *sets], out) == 0
    assert any(
        line.startswith("warning: tilt.theta_start_deg") for line in out.getvalue().splitlines()
    )
    out = io.StringIO()
    assert main(["validate", NACL], out) == 0
    assert "warning" not in out.getvalue()


def test_prediction_follows_the_model() -> None:
    p = load_protocol(LOW_PE).protocol
    pr = predict(p, (9.0, 5.0, 1.0))
    m = pile_model(p)
    # θ(t) is the protocol's law; the band holds it.
    t = np.array(pr.time_s)
    assert np.allclose(pr.theta_deg, np.degrees(m.curve_rad(t, math.radians(15.0))), atol=1e-9)
    lo, hi = np.array(pr.theta_band_deg).T
    assert np.all(lo <= np.array(pr.theta_deg) + 1e-12)
    assert np.all(np.array(pr.theta_deg) <= hi + 1e-12)
    assert np.all(hi - lo >= 0) and np.max(hi - lo) > 0.5
    # The times to reach the angles: the curve passes the angle then, and later ones later.
    times = [r.time_s for r in pr.reach]
    assert times == sorted(times)
    for r in pr.reach:
        at = float(np.degrees(m.curve_rad(np.array([r.time_s]), math.radians(15.0)))[0])
        assert at == pytest.approx(r.angle_deg, abs=1e-6)
        assert r.band_s[0] <= r.time_s <= r.band_s[1]
    assert pr.flat.angle_deg == FLAT_DEG and pr.flat_within_record and pr.flat_within_lifetime
    short = load_protocol(LOW_PE, ["sample.lifetime_s=600.0"]).protocol
    assert not predict(short).flat_within_lifetime  # sediments 300 s, flat after ~14 min
    assert pr.fast_phase_s == pytest.approx(m.fast_phase_duration_s(math.radians(15.0)))
    assert any("no logarithmic regime" in w for w in pr.warnings)


def test_predict_command(capsys: pytest.CaptureFixture[str]) -> None:
    out = io.StringIO()
    assert main(["predict", "silica-4.40um", "--json", "--angle", "7.5"], out) == 0
    doc = json.loads(out.getvalue())
    assert doc["batch"] == "silica-4.40um" and round(doc["peclet"]) == 397
    assert doc["peclet_range"][0] < 397 < doc["peclet_range"][1]
    (reach,) = doc["reach"]
    assert reach["angle_deg"] == 7.5 and 30 < reach["time_s"] < 172800
    assert doc["flat_within_record"] is False and doc["flat_within_lifetime"] is False
    assert doc["warnings"] == []
    out = io.StringIO()
    assert main(["predict", NACL], out) == 0
    text = out.getvalue()
    assert "tilt to 30°" in text and "flattens not within the record" in text
    assert main(["predict", "no-such-batch"], io.StringIO()) != 0
    assert "Traceback" not in capsys.readouterr().err
