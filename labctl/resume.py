"""``labctl resume RUN.h5 [--lab LAB]``: continue an interrupted run, into the same file.

A run closed as ``interrupted`` (``labctl recover``) or ``failed`` by a device fault goes on
with the rest of its steps on the same sample: the record of its last avalanche continues
(the time axis still counts from that avalanche's tilt; the gap is one event, no frame is
invented; captures whose time passed during the gap are taken at once, the others on
schedule), then the next θ_start of a series and the finish. Before the record continues
nothing moves and nothing is referenced: the stage is only read, and it must stand, in
closed loop and referenced, within 0.01° of where the run file left it, else the resume is
refused before the file is touched. A stage that lost its reference cannot continue a
record (the reference move would turn the sample).

On the simulated rigs the world is rebuilt from the run's seed and replays the run's stage
moves (from its events) on a clock that starts where the original one did and then jumps
over the gap, and the simulated or emulated controller comes back as a controller that
stayed powered (servo on, referenced, at the last position), so θ agrees with the truth as
in an uninterrupted run. A resumed part's device logs are kept beside the original ones
(``resumed-<UTC>-c867-emulator.jsonl``).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

from labctl.engine import Calibration, Reporter
from labctl.errors import UserError
from labctl.lab import SHIPPED, LoadedLab, load_lab
from labctl.plan import RigTiming, make_plan
from labctl.progress import calibration_name, parse_utc, read_progress
from labctl.protocol import LoadedProtocol, validate_data
from labctl.recover import writer_alive_problem
from labctl.rig import SimHistory, build_rig
from labctl.runner import ResumeSpec, RunRequest, run_on_rig
from labctl.steps import Record, Step, Tilt, build_steps
from labctl.store import open_run, run_dir_path

RESUMABLE = ("interrupted", "failed")
POSITION_TOLERANCE_DEG = 0.01
_MOVE = re.compile(
    r"^stage (-?\d+(?:\.\d+)?) -> (-?\d+(?:\.\d+)?) deg at (\d+(?:\.\d+)?) deg/s in "
    r"(\d+(?:\.\d+)?) s"
)


@dataclass(frozen=True)
class StopPoint:
    """Where an interrupted run stopped, as its run file tells."""

    status: str
    avalanche: int
    """The last avalanche begun (1-based)."""
    frames: int
    """Frames recorded in it."""
    record_done: bool
    position_deg: float
    """Where the stage was left, degrees."""
    tilt_end_clock_s: float
    """The avalanche's t = 0 on the original run's clock."""
    tilt_end_utc: dt.datetime
    last_clock_s: float
    """The last moment the run file knows of, on the original clock."""
    last_wall_utc: dt.datetime | None
    """When the writer was last seen alive (real time)."""
    moves: tuple[tuple[float, float, float, float], ...]
    """Every completed stage move: ``(t0_s, start_deg, target_deg, speed_deg_s)``."""
    protocol_text: str
    provenance: dict[str, Any]


def read_stop_point(run_file: Path) -> StopPoint:
    """Read where ``run_file`` stopped; a :class:`UserError` if it cannot be continued."""
    with open_run(run_file) as run:
        if run.status == "running":
            raise UserError(
                f"{run_file}: status is 'running'; if its writer died, close it first with "
                f"`labctl recover {run_file}`"
            )
        if run.status not in RESUMABLE:
            raise UserError(
                f"{run_file}: status is {run.status!r}; only an interrupted run (or one that "
                "failed on a device fault) can be continued"
            )
        if not run.avalanches:
            raise UserError(
                f"{run_file}: no avalanche began before it stopped; nothing to continue "
                "(start a new run)"
            )
        av = run.avalanches[-1]
        events = run.events
        moves: list[tuple[float, float, float, float]] = []
        tilt_events: list[tuple[float, float]] = []  # (clock s, end position) of each tilt
        for e in events:
            m = _MOVE.match(e.message)
            if m is None or not math.isfinite(e.time_s):
                continue
            start, end, speed, took = (float(g) for g in m.groups())
            moves.append((e.time_s - took, start, end, speed))
            if e.step == "tilt":
                tilt_events.append((e.time_s, end))
        moves.sort()
        t0_events = [
            e.time_s
            for e in events
            if e.avalanche == av.index and e.step == "tilt" and "t = 0" in e.message
        ]
        if not t0_events or len(tilt_events) < av.index:
            raise UserError(f"{run_file}: the events do not say when avalanche {av.index} began")
        times = build_steps_record_times(run.protocol_text, run_file)
        early = any(e.avalanche == av.index and e.message.startswith("early stop") for e in events)
        record_done = early or av.n_frames >= len(times)
        stage = av.stage_deg[-1] if av.n_frames else math.nan
        position = float(stage) if math.isfinite(stage) else moves[-1][2]
        if record_done and moves:
            position = moves[-1][2]
        finite = [e.time_s for e in events if math.isfinite(e.time_s)]
        last_clock = max([*finite, t0_events[-1] + (float(av.time_s[-1]) if av.n_frames else 0)])
        progress = read_progress(run_dir_path(run_file)) or {}
        last_wall = parse_utc(progress.get("heartbeat_utc"))
        if last_wall is None and events:
            last_wall = parse_utc(max((e.utc for e in events if e.time_s == e.time_s), default=""))
        return StopPoint(
            status=run.status,
            avalanche=av.index,
            frames=av.n_frames,
            record_done=record_done,
            position_deg=position,
            tilt_end_clock_s=t0_events[-1],
            tilt_end_utc=dt.datetime.fromisoformat(av.start_time),
            last_clock_s=last_clock,
            last_wall_utc=last_wall,
            moves=tuple(moves),
            protocol_text=run.protocol_text,
            provenance=dict(run.provenance),
        )


def build_steps_record_times(protocol_text: str, run_file: Path) -> tuple[float, ...]:
    """The capture times of one record of the run's protocol, s after the tilt."""
    steps = build_steps(_protocol(protocol_text, run_file).protocol)
    return next(s.times_s for s in steps if isinstance(s, Record))


def _protocol(text: str, run_file: Path) -> LoadedProtocol:
    import tomllib

    where = f"{run_file}:/protocol"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where}: the stored protocol does not parse: {exc}") from None
    proto, problems = validate_data(where, data)
    if proto is None:
        raise UserError("; ".join(str(p) for p in problems))
    return LoadedProtocol(where, proto, text)


def _lab(stop: StopPoint, lab_arg: str | None, run_file: Path) -> LoadedLab:
    if lab_arg is not None:
        return load_lab(lab_arg)
    source = str(stop.provenance.get("lab_source") or "")
    if source in SHIPPED or (source and Path(source).is_file()):
        return load_lab(source)
    raise UserError(f"{run_file}: give --lab LAB (the run's lab file {source!r} is not here)")


def remaining_steps(steps: tuple[Step, ...], stop: StopPoint) -> tuple[list[Step], Tilt]:
    """The steps after the stop, and the tilt of the stopped avalanche."""
    k = stop.avalanche
    i_record = next(i for i, s in enumerate(steps) if isinstance(s, Record) and s.avalanche == k)
    tilt = next(s for s in steps if isinstance(s, Tilt) and s.avalanche == k)
    rest = list(steps[i_record + 1 :])
    if not stop.record_done:
        record = steps[i_record]
        assert isinstance(record, Record)
        rest.insert(0, replace(record, times_s=record.times_s[stop.frames :]))
    return rest, tilt


def resume(run_file: Path, lab_arg: str | None, reporter: Reporter, out: TextIO) -> int:
    """Continue ``run_file``; returns the exit code of the continued run."""
    from labctl.ownership import claims, lab_devices

    problem = writer_alive_problem(run_file)
    if problem is not None:
        raise UserError(problem)
    stop = read_stop_point(run_file)
    loaded = _protocol(stop.protocol_text, run_file)
    lab = _lab(stop, lab_arg, run_file)
    p = loaded.protocol
    # The steps as the run built them: its record spaced by the lab camera's cycle.
    steps = build_steps(p, capture_cycle_s=RigTiming.for_lab(lab.lab).capture_s)
    rest, tilt = remaining_steps(steps, stop)
    if not stop.record_done:
        cal_path = run_dir_path(run_file) / calibration_name(stop.avalanche)
        try:
            tracker: dict[str, Any] | None = json.loads(cal_path.read_text())
        except (OSError, ValueError):
            raise UserError(
                f"{cal_path}: the θ calibration of avalanche {stop.avalanche} is missing; "
                "its record cannot be continued"
            ) from None
    else:
        tracker = None
    seed = stop.provenance.get("seed")
    rig_kind = str(stop.provenance.get("rig") or "")
    time_scale = float(stop.provenance.get("time_scale") or 100.0)
    through = rig_kind == "through-drivers"
    now_wall = dt.datetime.now(dt.UTC)
    gap_s = (now_wall - stop.last_wall_utc).total_seconds() if stop.last_wall_utc else 0.0
    history = None
    if lab.lab.simulated:
        scale = 1.0 if lab.lab.stage.backend == "sim" and not through else time_scale
        history = SimHistory(0.0, stop.last_clock_s + max(gap_s, 0.0) * scale, stop.moves)
    command = " ".join(["labctl", *sys.argv[1:]])
    with claims(lab_devices(lab.lab), command):
        rig = build_rig(
            p,
            lab.lab,
            seed=int(seed) if isinstance(seed, int) else 0,
            through_drivers=through,
            time_scale=time_scale,
            history=history,
        )
        try:
            _check_stage(rig, stop, run_file)
        except BaseException:
            rig.close()
            raise
        if history is not None:
            tilt_end_s = stop.tilt_end_clock_s
        else:
            elapsed = (dt.datetime.now(dt.UTC) - stop.tilt_end_utc).total_seconds()
            tilt_end_s = rig.clock.now_s() - elapsed
        since_tilt = rig.clock.now_s() - tilt_end_s
        last = stop.frames
        gap_note = (
            f"resumed after a gap: the last frame ({last} of avalanche {stop.avalanche}) was "
            f"followed by nothing for {max(gap_s, 0.0):.0f} s of real time; the record goes on "
            f"at t = {since_tilt:.1f} s after the tilt, no frame invented"
            if not stop.record_done
            else f"resumed after avalanche {stop.avalanche}'s record: the next steps follow"
        )
        from labctl.engine import Rejoin

        calibration = None
        if not stop.record_done:
            calibration = _calibration_from(run_file, stop.avalanche)
        rejoin = Rejoin(
            avalanche=stop.avalanche,
            origin_deg=stop.position_deg - tilt.move.target_deg,
            position_deg=stop.position_deg,
            tilt_end_s=tilt_end_s,
            tilt_end_utc=stop.tilt_end_utc,
            calibration=calibration,
            message=gap_note,
            tolerance_deg=POSITION_TOLERANCE_DEG,
        )
        plan = make_plan(p, RigTiming.for_lab(lab.lab), 0, steps=rest)
        stamp = now_wall.strftime("%Y%m%dT%H%M%SZ")
        spec = ResumeSpec(
            path=run_file,
            continue_avalanche=not stop.record_done,
            avalanche=stop.avalanche,
            plan=plan,
            rejoin=rejoin,
            tracker_calibration=tracker,
            log_prefix=f"resumed-{stamp}-",
        )
        req = RunRequest(
            protocol=loaded,
            lab=lab,
            out_dir=run_file.parent,
            seed=int(seed) if isinstance(seed, int) else 0,
            through_drivers=through,
            time_scale=time_scale,
            command_line=command,
        )
        print(
            f"labctl resume: {run_file.name}: avalanche {stop.avalanche}, "
            f"{stop.frames} frames recorded, {sum(s.captures for s in plan.steps)} to go",
            file=out,
        )
        now_run_utc = stop.tilt_end_utc + dt.timedelta(seconds=since_tilt)
        return run_on_rig(
            req,
            rig,
            run_file.stem,
            now_run_utc,
            0,
            reporter,
            out,
            None,
            resume=spec,
        )


def _check_stage(rig: Any, stop: StopPoint, run_file: Path) -> None:
    """Refuse (before the file is touched) unless the stage stands, in closed loop and
    referenced, where the run file left it. Connecting only reads."""
    stage = rig.stage
    stage.connect()
    if not (stage.servo_on() and stage.is_referenced()):
        raise UserError(
            f"{run_file}: the stage is not referenced and in closed loop; continuing would "
            "need a reference move, which turns the sample: the record cannot be resumed"
        )
    position = float(stage.position_deg())
    if abs(position - stop.position_deg) > POSITION_TOLERANCE_DEG:
        raise UserError(
            f"{run_file}: the stage is at {position:.4f} deg, the run file left it at "
            f"{stop.position_deg:.4f} deg (more than {POSITION_TOLERANCE_DEG:g} deg apart); "
            "nothing was moved, the run is not resumed"
        )


def _calibration_from(run_file: Path, avalanche: int) -> Calibration:
    """The drum geometry and roll the avalanche was recorded with (for the run file)."""
    import numpy as np

    with open_run(run_file) as run:
        av = run.avalanche(avalanche)
        geometry = av.drum_geometry.as_array()
        roll = np.asarray(av.roll_offset_deg, dtype=float)
    return Calibration(centers_px=geometry[:, :2], radii_px=geometry[:, 2], roll_deg=roll, extra={})
