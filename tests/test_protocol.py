"""Protocol files: shipped batches, strict validation, overrides, schema, schedule."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl import protocol as proto
from labctl.errors import InvalidFileError, UserError

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = sorted((ROOT / "protocols").glob("*.toml"))
BASE = ROOT / "protocols" / "silica-2.68um.toml"


def problems_of(tmp_path: Path, text: str, overrides: tuple[str, ...] = ()) -> list[str]:
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(InvalidFileError) as exc:
        proto.load_protocol(f, overrides)
    return [f"{p.field}: {p.message}" for p in exc.value.problems]


def base_text() -> str:
    return BASE.read_text()


def test_every_shipped_protocol_is_valid() -> None:
    names = {p.stem for p in PROTOCOLS}
    assert {
        "silica-1.55um",
        "silica-2.06um",
        "silica-2.36um",
        "silica-2.68um",
        "silica-4.40um",
        "silica-2.36um-nacl",
    } <= names
    for path in PROTOCOLS:
        lp = proto.load_protocol(path)
        p = lp.protocol
        assert p.batch.name == path.stem
        # Above θ_c: 8° in water, 15° in NaCl, where the experiment compares at 30°.
        assert p.tilt.angles_deg == ([30.0] if p.batch.salt_mol_l else [15.0])
        assert p.tilt.angles_deg[0] > p.theta_c_deg
        assert p.record.duration_s == 48 * 3600
        assert p.record.schedule == "dense-then-log"
        assert p.record.min_interval_s is None  # as dense as the camera allows


def test_salt_raises_theta_c() -> None:
    water = proto.load_protocol(ROOT / "protocols/silica-2.36um.toml").protocol
    salt = proto.load_protocol(ROOT / "protocols/silica-2.36um-nacl.toml").protocol
    assert water.theta_c_deg == 8.0
    assert salt.theta_c_deg == 15.0
    assert salt.batch.salt_mol_l == pytest.approx(1e-2)


def test_unknown_key_is_an_error(tmp_path: Path) -> None:
    text = base_text().replace("[stir]", "[stir]\nturn = 3")
    assert problems_of(tmp_path, text) == [
        "stir.turn: unknown key (not part of the protocol format)"
    ]


def test_unknown_section_is_an_error(tmp_path: Path) -> None:
    probs = problems_of(tmp_path, base_text() + "\n[stirr]\nturns = 1\n")
    assert probs == ["stirr: unknown key (not part of the protocol format)"]


def test_strings_are_never_numbers(tmp_path: Path) -> None:
    text = base_text().replace("diameter_um = 2.68", 'diameter_um = "2.68"')
    (p,) = problems_of(tmp_path, text)
    assert p.startswith("batch.diameter_um: Input should be a valid number")


def test_beads_must_be_denser_than_fluid(tmp_path: Path) -> None:
    text = base_text().replace("density_kg_m3 = 1850.0", "density_kg_m3 = 990.0")
    (p,) = problems_of(tmp_path, text)
    assert p.startswith("batch.density_kg_m3: beads (990 kg/m³) must be denser than the fluid")


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("tilt.theta_start_deg=91", "tilt.theta_start_deg"),
        ("tilt.theta_start_deg=[10, -95]", "tilt.theta_start_deg[1]"),
        ("tilt.speed_deg_s=721", "tilt.speed_deg_s"),
        ("stir.speed_deg_s=0", "stir.speed_deg_s"),
        ("sediment.duration_s=-1", "sediment.duration_s"),
        ("record.frames=1", "record.frames"),
        ("record.frames=2.5", "record.frames"),
        ('record.schedule="cubic"', "record.schedule"),
        ("drum.fill_fraction=1.2", "drum.fill_fraction"),
        ("record.duration_s=nan", "record.duration_s"),
        ("tilt.theta_start_deg=0", "tilt.theta_start_deg"),
        ("record.stop_below_deg=20", "record.stop_below_deg"),
        ("batch.salt_mol_l=0.5", "model.theta_c_deg"),
        ("record.min_interval_s=1000", "record.frames"),
    ],
)
def test_physical_sanity(tmp_path: Path, override: str, field: str) -> None:
    probs = problems_of(tmp_path, base_text(), (override,))
    assert [p.split(":")[0] for p in probs] == [field], probs


def test_overrides_are_applied_and_recorded(tmp_path: Path) -> None:
    lp = proto.load_protocol(BASE, ["tilt.theta_start_deg=[10, 20]", "record.frames=50"])
    assert lp.protocol.tilt.angles_deg == [10.0, 20.0]
    assert lp.protocol.record.frames == 50
    again = tmp_path / "again.toml"
    again.write_text(lp.text)
    reread = proto.load_protocol(again).protocol
    assert reread == lp.protocol
    assert "# --set record.frames=50" in lp.text


def test_bad_override_syntax() -> None:
    with pytest.raises(UserError, match=r"expected key\.path=value"):
        proto.load_protocol(BASE, ["record.frames"])
    with pytest.raises(UserError, match="is not a section"):
        proto.load_protocol(BASE, ["batch.name.x=1"])


def test_override_with_bare_string() -> None:
    lp = proto.load_protocol(BASE, ["batch.name=my-batch"])
    assert lp.protocol.batch.name == "my-batch"


def test_missing_file_and_syntax_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="no such file"):
        proto.load_protocol(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[batch\n")
    with pytest.raises(InvalidFileError, match="TOML syntax error"):
        proto.load_protocol(bad)


def test_schema_describes_the_sections() -> None:
    schema = proto.json_schema()
    json.dumps(schema)
    assert {"batch", "drum", "stir", "sediment", "tilt", "record"} <= set(schema["required"])
    assert schema["$defs"]["Batch"]["additionalProperties"] is False


def test_derived_numbers() -> None:
    d = proto.derived(proto.load_protocol(ROOT / "protocols/silica-4.40um.toml").protocol)
    assert round(d["peclet"]) == 397
    # The tan law's slope near θ_c = 8°: −ln 10 cos²θ_c / (αPe) per decade.
    assert d["creep_slope_deg_per_decade"] == pytest.approx(
        -math.degrees(math.log(10) / (2.64 * d["peclet"])) * math.cos(math.radians(8.0)) ** 2
    )
    assert d["gravitational_length_um"] == pytest.approx(4.40 / d["peclet"])


def test_log_schedule_respects_min_interval() -> None:
    shipped = proto.load_protocol(BASE).protocol.record
    r = shipped.model_copy(update={"schedule": "log", "min_interval_s": 0.5})
    t = proto.capture_times_s(r, capture_cycle_s=1.5)
    assert t.size == r.frames
    assert t[0] == pytest.approx(r.first_s)
    assert t[-1] == pytest.approx(r.duration_s)
    assert np.all(np.diff(t) >= 0.5 - 1e-9)  # the protocol's own spacing wins
    late = t[t > 1000]
    ratios = late[1:] / late[:-1]
    assert np.allclose(ratios, ratios[0], rtol=1e-6)  # geometric once spacing is free


def test_dense_then_log_follows_the_camera_then_the_log() -> None:
    r = proto.load_protocol(BASE).protocol.record
    assert r.schedule == "dense-then-log" and r.min_interval_s is None
    t = proto.capture_times_s(r, capture_cycle_s=1.5)
    gaps = np.diff(t)
    assert t.size == r.frames and t[0] == pytest.approx(r.first_s)
    assert t[-1] == pytest.approx(r.duration_s)
    dense = int(np.argmax(~np.isclose(gaps, 1.5)))  # captures back to back at the cycle
    assert 30 < dense < 60
    assert np.all(gaps >= 1.5 - 1e-9)
    ratios = t[dense + 1 :] / t[dense:-1]
    assert np.allclose(ratios, ratios[0], rtol=1e-9)  # then geometric to the end
    # The spacing is continuous where they meet: one cycle, grown by under 2 %.
    assert 1.5 <= gaps[dense] < 1.5 * 1.02


@settings(max_examples=50, deadline=None)
@given(
    frames=st.integers(2, 500),
    first=st.floats(0.01, 10),
    duration=st.floats(1000, 2e5),
    gap=st.floats(0, 3),
)
def test_dense_then_log_is_increasing_bounded_and_never_denser_than_the_gap(
    frames: int, first: float, duration: float, gap: float
) -> None:
    t = proto.dense_then_log_s(first, duration, frames, gap)
    assert t.size == frames and t[0] == pytest.approx(first)
    assert np.all(np.diff(t) > 0)
    assert np.all(np.diff(t) >= gap * (1 - 1e-9))
    if gap * (frames - 1) <= duration - first:
        assert t[-1] == pytest.approx(duration)
    else:  # they cannot fit: every gap apart, past the duration (the plan warns)
        assert np.allclose(np.diff(t), gap) and t[-1] > duration


@settings(max_examples=50, deadline=None)
@given(
    frames=st.integers(2, 500),
    first=st.floats(0.01, 10),
    duration=st.floats(1000, 2e5),
    gap=st.floats(0, 1),
    linear=st.booleans(),
)
def test_schedules_are_increasing_and_bounded(
    frames: int, first: float, duration: float, gap: float, linear: bool
) -> None:
    r = proto.Record(
        duration_s=duration,
        frames=frames,
        schedule="linear" if linear else "log",
        first_s=first,
        min_interval_s=gap,
    )
    t = proto.capture_times_s(r)
    assert t.size == frames
    steps = np.diff(t)
    assert np.all(steps > 0), steps.min()  # strictly increasing, also with no minimum gap
    assert np.all(steps >= gap - 1e-9)
    assert t[0] == pytest.approx(first)
    # Bounded by the record: nothing before the first capture time or after the duration
    # (frames · gap ≤ 500 s here, far less than any duration drawn).
    assert t.min() >= first and t.max() <= duration * (1 + 1e-12), (t.min(), t.max())


def test_bursts_join_the_schedule_at_the_cameras_cycle_or_slower() -> None:
    base = proto.load_protocol(ROOT / "protocols/silica-2.68um.toml")
    burst = "record.bursts=[{at_s = 300.0, frames = 40, interval_s = 1.5}]"
    p = proto.load_protocol(ROOT / "protocols/silica-2.68um.toml", [burst]).protocol
    cycle = 0.5  # the camera's capture cycle
    t = proto.capture_times_s(p.record, cycle)
    b = 300.0 + 1.5 * np.arange(40)
    assert np.all(np.isin(b, t))  # every burst capture is in the schedule
    inside = (t >= 300.0 - cycle) & (t <= b[-1] + cycle)
    assert np.array_equal(t[inside], b)  # and nothing else within its span
    assert np.all(np.diff(t) >= cycle - 1e-9)
    plain = proto.capture_times_s(base.protocol.record, cycle)
    outside = (plain < 300.0 - cycle) | (plain > b[-1] + cycle)
    assert t.size == int(outside.sum()) + 40
    # The run file's protocol text (re-serialised with the override) reads back the same.
    text = proto.load_protocol(ROOT / "protocols/silica-2.68um.toml", [burst]).text
    assert proto.validate_data("x", tomllib.loads(text))[0] == p


@pytest.mark.parametrize(
    ("burst", "field"),
    [
        ("[{at_s = 300.0, frames = 10, interval_s = 0.2}]", "record.bursts[0].interval_s"),
        ("[{at_s = 172000.0, frames = 1000, interval_s = 1.0}]", "record.bursts[0].frames"),
        (
            "[{at_s = 300.0, frames = 10, interval_s = 1.0}, "
            "{at_s = 305.0, frames = 3, interval_s = 1.0}]",
            "record.bursts[1].at_s",
        ),
    ],
)
def test_bad_bursts_are_named(burst: str, field: str) -> None:
    with pytest.raises(InvalidFileError) as exc:
        sets = ["record.min_interval_s=0.5", f"record.bursts={burst}"]
        proto.load_protocol(ROOT / "protocols/silica-2.68um.toml", sets)
    assert [p.field for p in exc.value.problems] == [field]
