"""The labctl command line: exit codes, one-line errors, JSON shapes."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

from labctl.cli import main

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = sorted(str(p) for p in (ROOT / "protocols").glob("*.toml"))
WATER = [
    str(ROOT / f"protocols/silica-{d}um.toml") for d in ("4.40", "2.68", "2.36", "2.06", "1.55")
]


def run(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def test_validate_json_reproduces_the_pe_table() -> None:
    code, text = run("validate", *WATER, "--json")
    assert code == 0
    rows = json.loads(text)
    assert [round(r["derived"]["peclet"]) for r in rows] == [397, 55, 33, 19, 6]
    for r in rows:
        assert r["valid"] is True and r["errors"] == []
        assert set(r["derived"]) >= {
            "peclet",
            "tau_s",
            "settling_speed_um_s",
            "gravitational_length_um",
            "creep_slope_deg_per_decade",
        }


def test_validate_reports_file_field_reason(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (ROOT / "protocols/silica-2.68um.toml").read_text().replace("turns = 3", "turns = -3")
    )
    code, text = run("validate", str(bad), PROTOCOLS[0])
    assert code == 1
    lines = text.splitlines()
    assert lines[0].startswith(f"{bad}: stir.turns: Input should be greater than 0")
    # −ln 10 cos²θ_c/(αPe): the tan law near θ_c = 8°.
    assert lines[1].endswith("valid (Pe = 6.12, tau = 322 s, creep slope -8.01 deg/decade)")
    code, text = run("validate", str(bad), "--json")
    (row,) = json.loads(text)
    assert row["valid"] is False and row["derived"] is None
    assert row["errors"][0]["field"] == "stir.turns"


def test_validate_set_is_validated_like_the_file() -> None:
    code, text = run("validate", WATER[0], "--set", "tilt.speed_deg_s=1000")
    assert code == 1
    assert "tilt.speed_deg_s: Input should be less than or equal to 720" in text


def test_schema_is_json() -> None:
    code, text = run("schema")
    assert code == 0
    assert json.loads(text)["title"] == "labctl protocol"


def test_plan_timeline() -> None:
    code, text = run("plan", WATER[1], "--json")
    assert code == 0
    plan = json.loads(text)
    steps = [s["step"] for s in plan["steps"]]
    assert steps == ["connect", "stir", "sediment", "zero", "tilt", "record", "finish"]
    assert plan["captures"] == 401
    assert plan["duration_s"] > 48 * 3600
    code, text = run("plan", WATER[1], "--set", "tilt.theta_start_deg=[10, 20]")
    assert code == 0
    rows = [line.split()[:2] for line in text.splitlines() if line.startswith("  ")]
    assert [n for n, step in rows if step == "record"] == ["1", "2"] and "ends" in text


def test_help_lists_every_command() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "labctl", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("validate", "schema", "plan", "run"):
        assert f"    {cmd}" in res.stdout


def test_user_mistakes_never_show_a_traceback(tmp_path: Path) -> None:
    cases = [
        ["plan", str(tmp_path / "missing.toml")],
        ["plan", WATER[0], "--set", "record.frames"],
        ["plan", WATER[0], "--set", "batch.nonsense=1"],
    ]
    for argv in cases:
        res = subprocess.run(
            [sys.executable, "-m", "labctl", *argv], capture_output=True, text=True
        )
        assert res.returncode == 1, res
        assert "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
