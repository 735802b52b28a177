"""Injected faults, scripted per run by the lab file's ``[faults]`` section.

Camera faults strike the simulated camera (lab ``sim`` on its virtual clock); wire and axis
faults strike the emulated C-867 that the C-867 driver talks to (stage backend
``c867-emulator``, over TCP so that a dropped link can be reconnected, or over a pty, where
a dropped link is gone for good). Every run goes through ``labctl run`` in this process.

Where the run can go on it must: it completes, each gap is an event with its cause, and no
frame the camera delivered is lost (frames captured = recorded = committed, the file
verified). Where it cannot (a camera that broke, a motion error, a link gone for good) it
must fail cleanly: status ``"failed"`` with the reason, the stage stop sent (or, with the
link gone, said to have failed), exit 1, one line on stderr, no traceback.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import pytest

from labctl.cli import main
from labctl.errors import InvalidFileError
from labctl.lab import load_lab
from labctl.store import open_run
from simulators.sim_camera import SimCamera

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")
QUICK = ["sediment.duration_s=40", "record.frames=16", "record.duration_s=400"]

SIM_LAB = """
[lab]
name = "sim-with-faults"
[stage]
backend = "sim"
[camera]
backend = "sim"
[sim]
reference_duration_s = 0.5
"""

EMULATED_LAB = """
[lab]
name = "c867-with-faults"
[stage]
backend = "c867-emulator"
emulator_link = "{link}"
reply_timeout_s = 0.2
[camera]
backend = "sim"
[sim]
reference_duration_s = 0.5
"""


def run_lab(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], lab_text: str, *extra: str
) -> dict[str, Any]:
    """``labctl run`` with ``lab_text``; the exit code, stderr, the run file's content."""
    lab = tmp_path / "lab.toml"
    lab.write_text(lab_text)
    out_dir = tmp_path / "runs"
    argv = ["run", PROTOCOL, "--lab", str(lab), "--out", str(out_dir), "--time-scale", "50"]
    for item in [*QUICK, *extra]:
        argv += ["--set", item]
    cameras: list[SimCamera] = []  # the simulated cameras the run builds, for their counts
    real_init = SimCamera.__init__

    def init(camera: SimCamera, *args: Any, **kwargs: Any) -> None:
        real_init(camera, *args, **kwargs)
        cameras.append(camera)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SimCamera, "__init__", init)
        code = main(argv, out=io.StringIO())
    err = capsys.readouterr().err
    (path,) = out_dir.glob("*.h5")
    side = out_dir / path.stem
    log_path = side / "c867-emulator.jsonl"
    with open_run(path) as run:
        end = run.events[-1]
        assert end.step == "end"
        captured, recorded = map(int, re.findall(r"captured (\d+), recorded (\d+)", end.message)[0])
        report = run.verify()
        rows_seq = [int(s) for av in run.avalanches for s in av.seq]
        assert report.ok, report
        return {
            "code": code,
            "stderr": err,
            "status": run.status,
            "reason": run.reason,
            "frames": run.n_frames,
            "captured": captured,
            "recorded": recorded,
            "served": sum(c.frames_served for c in cameras),
            "avalanches": len(run.avalanches),
            "rows_seq": rows_seq,
            "events": [f"{e.step}: {e.message}" for e in run.events],
            "end": end.message,
            "log": [json.loads(x) for x in log_path.read_text().splitlines()]
            if log_path.exists()
            else [],
            "crash": (side / "crash.txt").exists(),
        }


def assert_nothing_lost(got: dict[str, Any]) -> None:
    """Every frame the simulated camera served (by its own count) is a row of the run file,
    except one zero frame per avalanche; the engine's end message agrees."""
    served, rows = got["served"], got["rows_seq"]
    assert len(rows) == got["frames"] == served - got["avalanches"], (served, rows, got["end"])
    assert len(set(rows)) == len(rows) and all(0 <= s < served for s in rows), rows
    assert got["captured"] == got["recorded"] == got["frames"], got["end"]
    assert not got["crash"]


def assert_failed_cleanly(got: dict[str, Any], cause: str, *, halted: bool = True) -> None:
    assert got["code"] == 1
    assert got["status"] == "failed" and cause in got["reason"], got["reason"]
    lines = got["stderr"].strip().splitlines()
    # One line says how the run ended; after a device fault a second one gives the resume
    # command (labctl run's hint), nothing else.
    hints = [line for line in lines[1:] if "continue the record with: labctl resume" in line]
    assert len(lines) == 1 + len(hints) <= 2, got["stderr"]
    assert "Traceback" not in got["stderr"], got["stderr"]
    assert lines[0].startswith(f"labctl run: failed: {cause}")
    if halted:
        assert "; stage halted;" in lines[0]
        assert "stage stop sent" in got["end"]
    else:
        assert "stage stop FAILED" in lines[0] and "stage stop FAILED" in got["end"]
    assert_nothing_lost(got)


def events_with(got: dict[str, Any], text: str) -> list[str]:
    return [e for e in got["events"] if text in e]


# -- the camera ------------------------------------------------------------------------------


@pytest.mark.parametrize("code", [-1, -7])
def test_camera_busy_errors_and_hang_leave_gaps_and_the_run_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], code: int
) -> None:
    lab = (
        SIM_LAB
        + f"""
[faults.camera]
busy = [4, 5]
error = [7]
error_code = {code}
timeout = [9]
hang = [11]
hang_s = 120.0
"""
    )
    got = run_lab(tmp_path, capsys, lab)
    assert got["code"] == 0 and got["status"] == "completed"
    gaps = events_with(got, "failed, gap recorded")
    assert len(gaps) == 5
    assert sum("CameraBusyError -110: camera busy" in g for g in gaps) == 2
    assert sum(f"CameraError {code}: unspecified camera error" in g for g in gaps) == 1
    assert sum("CameraTimeoutError -10: capture timed out" in g for g in gaps) == 2  # + hang
    assert got["frames"] == 16 - 5  # the schedule less the gaps
    assert (
        "faults injected: camera busy 2, camera error 1, camera hang 1, camera timeout 1"
        in (got["end"])
    )
    assert_nothing_lost(got)


def test_camera_disconnect_is_reconnected(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = (
        SIM_LAB
        + """
[faults.camera]
disconnect = [6]
disconnect_s = 30.0
"""
    )
    got = run_lab(tmp_path, capsys, lab)
    assert got["code"] == 0 and got["status"] == "completed"
    assert any("camera disconnected" in g for g in events_with(got, "gap recorded"))
    assert len(events_with(got, "camera reconnected and configured")) == 1
    assert_nothing_lost(got)


def test_a_camera_that_breaks_fails_the_run_cleanly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    got = run_lab(tmp_path, capsys, SIM_LAB + "[faults.camera]\nbroken_from = 8\n")
    assert_failed_cleanly(got, "CameraError during record")
    assert got["frames"] == 6  # attempts 2..7 of the record; the zero frame was attempt 1


# -- the emulated C-867 ---------------------------------------------------------------------


def replies_to(log: list[dict[str, Any]], command: str) -> list[str | None]:
    """For every ``command`` received, the line sent next before the next command (None if
    the controller sent nothing)."""
    out: list[str | None] = []
    for i, e in enumerate(log):
        if e["dir"] == "rx" and e["text"] == command:
            nxt = log[i + 1] if i + 1 < len(log) else None
            out.append(nxt["text"] if nxt is not None and nxt["dir"] == "tx" else None)
    return out


def test_wire_faults_are_absorbed_and_the_link_reconnected(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = (
        EMULATED_LAB.format(link="tcp")
        + """
[faults.c867]
silence = [{command = "POS?", at = [11]}]
garbage = [{command = "POS?", at = [13]}]
late = [{command = "POS?", at = [15], delay_s = 0.4}]
disconnect = [{command = "POS?", at = [17]}]
ont_stuck = [{command = "ONT?", at = [2]}]
"""
    )
    got = run_lab(tmp_path, capsys, lab)
    assert got["code"] == 0 and got["status"] == "completed", got["stderr"]
    log = got["log"]
    pos = replies_to(log, "POS? 1")
    assert pos[10] is None  # the 11th POS? went unanswered
    assert pos[12] is not None and "garbage" in pos[12]
    late = [i for i, e in enumerate(log) if e["dir"] == "rx" and e["text"] == "POS? 1"][14]
    answer = next(e for e in log[late:] if e["dir"] == "tx")
    assert answer["wall_s"] - log[late]["wall_s"] >= 0.4
    assert [e["text"] for e in log if e["dir"] == "rx"].count("CSV?") == 2  # reconnected
    assert len(events_with(got, "stage link reconnected")) == 1
    assert len(events_with(got, "on-target flag not seen")) == 1
    assert (
        "c867 disconnect 1, c867 garbage 1, c867 late 1, c867 ont_stuck 1, c867 silence 1"
        in (got["end"])
    )
    assert got["frames"] == 16
    assert_nothing_lost(got)


def test_a_motion_error_fails_the_run_cleanly_with_the_stage_halted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = (
        EMULATED_LAB.format(link="pty")
        + """
[faults.c867]
motion_error = [{command = "POS?", at = [14]}]
"""
    )
    got = run_lab(tmp_path, capsys, lab)
    assert_failed_cleanly(got, "MotionError during record")
    log = got["log"]
    error = next(i for i, e in enumerate(log) if e["text"] == "-1024")
    assert any(e["dir"] == "rx" and e["text"].split()[0] in ("HLT", "#24") for e in log[error:])
    assert 0 < got["frames"] < 16


def test_a_link_gone_for_good_fails_cleanly_and_says_the_stop_failed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = (
        EMULATED_LAB.format(link="pty")
        + """
[faults.c867]
disconnect = [{command = "POS?", at = [14]}]
"""
    )
    got = run_lab(tmp_path, capsys, lab)
    assert_failed_cleanly(got, "StageConnectionError during record", halted=False)
    assert len(events_with(got, "stage reconnect failed")) >= 1


# -- the [faults] section is validated like the rest of the lab file -----------------------


@pytest.mark.parametrize(
    ("section", "field"),
    [
        ("[faults.camera]\nbusy = [0]\n", "faults.camera.busy"),
        ("[faults.camera]\nbusy = {every = -1}\n", "faults.camera.busy.every"),
        ("[faults.camera]\nerror_code = 7\n", "faults.camera.error_code"),
        ("[faults.camera]\nflaky = [3]\n", "faults.camera.flaky"),
        ('[faults.c867]\nsilence = [{command = "XYZ?"}]\n', "faults.c867.silence[0].command"),
        (
            '[faults.c867]\nlate = [{command = "POS?", delay_s = 0}]\n',
            "faults.c867.late[0].delay_s",
        ),
        ('[faults.c867]\nsilence = [{command = "POS?"}]\n', "faults.c867"),
    ],
)
def test_fault_sections_are_validated(tmp_path: Path, section: str, field: str) -> None:
    path = tmp_path / "lab.toml"
    path.write_text(SIM_LAB + section)
    with pytest.raises(InvalidFileError) as info:
        load_lab(str(path))
    fields = [p.field for p in info.value.problems]
    assert field in fields or any(f.startswith(field) for f in fields), fields
    lines = str(info.value).splitlines()
    assert any(line.startswith(f"{path}: {field}") for line in lines), lines
    for line in lines:  # FILE: field: reason
        assert re.fullmatch(rf"{re.escape(str(path))}: faults\.[^:]+: \S.*", line), line


def test_each_fault_section_maps_onto_its_device_fault_model_field_for_field() -> None:
    """[faults.camera] and [faults.c867] are the simulators' fault models, one to one."""
    import dataclasses

    from labctl.lab import C867Faults as C867Section
    from labctl.lab import CameraFaults as CameraSection
    from simulators.faults import C867Faults, CameraFaults

    for section, model in ((CameraSection, CameraFaults), (C867Section, C867Faults)):
        assert set(section.model_fields) == {f.name for f in dataclasses.fields(model)}
    lab = CameraSection.model_validate({"busy": [2, 3], "hang_s": 5.0, "error_code": -7})
    faults = CameraFaults.from_section(lab.model_dump())
    assert faults.busy.hits(2) and faults.busy.hits(3) and not faults.busy.hits(1)
    assert (faults.hang_s, faults.error_code) == (5.0, -7)
    c867 = C867Section.model_validate(
        {"late": [{"command": "POS?", "at": [4], "delay_s": 2.0, "replies": 3}]}
    )
    (rule,) = C867Faults.from_section(c867.model_dump()).late
    assert (rule.command, rule.replies, rule.delay_s) == ("POS?", 3, 2.0)
    assert rule.schedule.hits(4) and not rule.schedule.hits(3)
