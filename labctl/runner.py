"""``labctl run``: one protocol, one rig, one run file — and a calm end whatever happens.

:func:`run_experiment` checks that the output folder is writable and can hold the planned
run, builds the rig from the lab file, opens the run file, runs the
:class:`~labctl.engine.Engine` and closes everything. SIGINT and SIGTERM are handed to
:meth:`Engine.interrupt <labctl.engine.Engine.interrupt>`: the stage stop goes out at
once (never cutting an exchange with the controller in the middle), the engine ends at its
next safe point, the run file is closed with status ``"aborted"`` and the step named, and
one line is printed (exit 130 for SIGINT, 143 for SIGTERM). A second Ctrl-C forces the
exit once the stage stop has been sent. Any other exception halts the stage, closes the
file as ``"failed"`` with the reason, and exits 1; the traceback of an unexpected error goes
into the run's side folder (``crash.txt``), not onto the operator's screen.

Beside the journal, the side folder ``DIR/<run-id>/`` gets ``progress.json``, rewritten
atomically after every frame the run file acknowledged, at every step and at every heartbeat
(``[monitor] heartbeat_s`` of the lab file, 30 s by default), and ``latest-frame.jpg``, a
reduced copy of the latest recorded frame (see :mod:`labctl.progress`), so another process
can follow a run (or tell a dead run from one that waits) without opening the locked HDF5
file; and, for rigs with an emulated C-867, the emulator's line log
(``c867-emulator.jsonl``: every line received and sent, with clock and wall time).

Why this module is long (about 700 lines): a run's lifecycle — checks, rig, run file,
engine, signals, halt, close, notice, device logs — is one sequence in which every step must
still end the run calmly when an earlier one failed, so it is kept in one place; the engine,
the store, the rig and the progress file are modules of their own.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import shutil
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from drivers.camera import Frame
from drivers.errors import DeviceError
from labctl.atomic import write_atomic
from labctl.engine import (
    STAGE_REFUSALS,
    Calibration,
    DrumReading,
    Engine,
    EngineOptions,
    FloatArray,
    Interrupted,
    Rejoin,
    Reporter,
    ThetaMeter,
)
from labctl.errors import UserError
from labctl.lab import SHIPPED, Lab, LoadedLab, NotifySection
from labctl.notify import Notice
from labctl.notify import send as send_notice
from labctl.ownership import AT_REST_TIMEOUT_S, Claim, claims, lab_devices
from labctl.plan import Plan
from labctl.progress import ProgressPublisher, calibration_name
from labctl.protocol import LoadedProtocol, Protocol
from labctl.report import ShowsTiming
from labctl.rig import Rig, build_rig

if TYPE_CHECKING:
    from labctl.protocol import Protocol
    from labctl.store import RunStatus, RunWriter

MeterFactory = Callable[["Protocol", Rig], ThetaMeter]
"""Makes the θ meter of a run (:class:`~labctl.estimate_meter.EstimateMeter` by default)."""

EXIT_SIGINT = 130
EXIT_SIGTERM = 143
SECOND_SIGNAL_WAIT_S = 1.0
"""How long a second Ctrl-C waits for the stage stop to go out before leaving, s."""
CONNECT_ATTEMPTS = 3
REPORT_WAIT_S = AT_REST_TIMEOUT_S + 1.0
"""How long the end of an interrupted run waits for its stop report, s."""


@dataclass(frozen=True)
class RunRequest:
    """What the operator asked for."""

    protocol: LoadedProtocol
    lab: LoadedLab
    out_dir: Path
    seed: int = 0
    through_drivers: bool = False
    time_scale: float = 100.0
    command_line: str = ""


@dataclass(frozen=True)
class ResumeSpec:
    """How :func:`run_on_rig` continues an interrupted run (see :mod:`labctl.resume`)."""

    path: Path
    continue_avalanche: bool
    """True when the last avalanche's record goes on; False when the next step starts."""
    avalanche: int
    plan: Plan
    """The remaining steps."""
    rejoin: Rejoin
    tracker_calibration: dict[str, Any] | None
    log_prefix: str
    """Names the device logs of this resumed part (the original run's stay as they are)."""


@dataclass(frozen=True)
class RunEnd:
    """How a run ended, for callers that report it (``labctl run --json``)."""

    path: Path
    """The run file (it may not exist when the run failed before opening it)."""
    status: str
    reason: str
    exit_code: int


class StoreRecorder:
    """The engine's :class:`~labctl.engine.Recorder` on a :class:`labctl.store.RunWriter`.

    The engine calls it from two threads (events from the main thread, records from its
    worker), the writer is single-threaded: one lock serialises the calls. After every
    acknowledged record the progress file and the latest-frame image are published.
    """

    def __init__(
        self,
        writer: RunWriter,
        clock_now: Callable[[], float],
        publisher: ProgressPublisher,
        schedule_s: FloatArray,
        avalanche: int = 0,
    ) -> None:
        self.writer = writer
        self._now = clock_now
        self._lock = threading.Lock()
        self._avalanche = avalanche
        """The open avalanche (a resumed run continues one)."""
        self.publisher = publisher
        self._schedule_s = schedule_s
        self.progress_path = publisher.path

    def begin_avalanche(
        self, theta_start_deg: float, start_time_utc: dt.datetime, calibration: Calibration
    ) -> None:
        geometry = np.column_stack([calibration.centers_px, calibration.radii_px])
        with self._lock:
            self._avalanche = self.writer.begin_avalanche(
                theta_start_deg, start_time_utc, geometry, calibration.roll_deg
            )
        tracker = calibration.extra.get("tracker")
        if isinstance(tracker, str):  # what a resumed run needs to measure as this one did
            with contextlib.suppress(OSError):
                write_atomic(
                    Path(self.writer.run_dir) / calibration_name(self._avalanche), tracker.encode()
                )

    def record(
        self,
        *,
        time_s: float,
        frame: Frame,
        reading: DrumReading,
        stage_deg: float,
        theta_true_deg: FloatArray | None,
    ) -> None:
        from labctl.store import frame_thumbnail

        codes = np.array([q.code for q in reading.quality], dtype=np.uint8)
        with self._lock:
            row = self.writer.record(
                time_s,
                frame.raw,
                reading.theta_deg,
                reading.sigma_deg,
                codes,
                theta_true_deg=theta_true_deg,
                stage_deg=stage_deg,
                seq=frame.seq,
                preview=frame_thumbnail(frame.pixels),
            )
            frames = int(self.writer.committed_frames)
        later = self._schedule_s[self._schedule_s > time_s]
        self.publisher.recorded(
            frames=frames,
            avalanche=self._avalanche,
            row=int(row),
            time_s=float(time_s),
            next_capture_s=float(later[0]) if later.size else None,
        )
        self.publisher.snapshot(frame.pixels, frames, float(time_s), force=False)

    def log_stage(self, time_s: float, position_deg: float) -> None:
        with self._lock:
            self.writer.log_stage(time_s, position_deg)

    def event(self, time_s: float, step: str, message: str) -> None:
        with self._lock:
            self.writer.event(time_s, step, message)

    def end_avalanche(self) -> None:
        with self._lock:
            self.writer.end_avalanche()
        self.publisher.flush_snapshot()


class PublishingReporter:
    """The operator's reporter, with every step also published in the progress file, and
    the ETA and next capture shown to it during the record."""

    def __init__(self, inner: Reporter, publisher: ProgressPublisher) -> None:
        self.inner = inner
        self.publisher = publisher

    def step(self, avalanche: int | None, name: str, duration_s: float, detail: str) -> None:
        self.publisher.step(avalanche, name)
        self.inner.step(avalanche, name, duration_s, detail)

    def progress(self, fraction: float, text: str) -> None:
        self.inner.progress(fraction, text)

    def live(
        self, time_s: float, reading: DrumReading, frames_done: int, frames_total: int
    ) -> None:
        if isinstance(self.inner, ShowsTiming):
            self.inner.show_timing(*self.publisher.timing())
        self.inner.live(time_s, reading, frames_done, frames_total)

    def note(self, text: str) -> None:
        self.inner.note(text)


class _Signals:
    """SIGINT/SIGTERM → :meth:`Engine.interrupt` (or :class:`Interrupted` before the engine
    exists); the second one forces the exit once the stage stop went out."""

    def __init__(self) -> None:
        self.count = 0
        self.engine: Engine | None = None
        self.closing = False
        """Set while the run is being closed: a first signal then changes nothing."""
        self._previous: dict[int, Any] = {}
        self.on_first: Callable[[], threading.Thread] | None = None
        """Called at the first signal: starts the thread that reports the stage stopped to
        the process that asked (``labctl stage stop``)."""
        self._reporter: threading.Thread | None = None

    def join_reporter(self) -> None:
        """Wait for the stop report started at the first signal."""
        if self._reporter is not None:
            self._reporter.join(REPORT_WAIT_S)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        engine = self.engine
        if self.count == 1:
            if self.on_first is not None:
                self._reporter = self.on_first()
            if self.closing:  # the stop, if one was due, is already out
                return
            if engine is None or engine.interrupt(name):
                raise Interrupted(name)
            return
        # Second signal: make sure the stop went out, then leave at once.
        sent = False
        if engine is not None:
            engine.request_halt()
            sent = engine.wait_halted(SECOND_SIGNAL_WAIT_S)
        what = "stage stop sent" if sent else "stage stop NOT confirmed: check the stage"
        sys.stderr.write(f"labctl run: second {name}, {what}, exiting now\n")
        sys.stderr.flush()
        os._exit(EXIT_SIGINT if signum == signal.SIGINT else EXIT_SIGTERM)

    @contextmanager
    def installed(self) -> Iterator[None]:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[int(signum)] = signal.signal(signum, self._handler)
        try:
            yield
        finally:
            for num, prev in self._previous.items():
                signal.signal(num, prev)


def make_run_id(batch: str, when: dt.datetime) -> str:
    """``YYYYmmdd-HHMMSS-<batch>``, safe as a file name."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in batch)[:60]
    return f"{when.strftime('%Y%m%d-%H%M%S')}-{safe}"


def _provenance(req: RunRequest, rig: Rig) -> dict[str, Any]:
    from labctl.store import collect_provenance

    extra: dict[str, Any] = {"rig": rig.kind, "lab_source": req.lab.source}
    if rig.time_scale is not None:
        extra["time_scale"] = rig.time_scale
    if rig.emulator_port is not None:
        extra["emulator_port"] = rig.emulator_port
    lab_path = "" if req.lab.source in SHIPPED else str(Path(req.lab.source).resolve())
    return collect_provenance(
        lab_file_text=req.lab.text,
        lab_file_path=lab_path,
        stage_identity=rig.stage.identity(),
        camera_identity=rig.camera.identity(),
        seed=req.seed if rig.kind != "real" else None,
        command_line=req.command_line.split() if req.command_line else None,
        extra=extra,
    )


def run_experiment(
    req: RunRequest,
    reporter: Reporter,
    out: TextIO,
    *,
    meter_factory: MeterFactory | None = None,
    on_end: Callable[[RunEnd], None] | None = None,
) -> int:
    """Run ``req``; print the run file's path at the end; return the exit code.

    ``on_end``, if given, is called once with how the run ended, after the file is closed
    (not when the run is refused before it starts: that raises a :class:`UserError`).

    The run owns the lab's real devices for its whole length (:mod:`labctl.ownership`); a
    device another process owns refuses the run before anything is touched."""
    with claims(lab_devices(req.lab.lab), req.command_line) as held:
        return _run_claimed(req, reporter, out, meter_factory, on_end, held.get("stage"))


def _run_claimed(
    req: RunRequest,
    reporter: Reporter,
    out: TextIO,
    meter_factory: MeterFactory | None,
    on_end: Callable[[RunEnd], None] | None,
    stage_claim: Claim | None,
) -> int:
    """:func:`run_experiment` once this process owns the rig's devices."""
    from labctl.store import DEFAULT_RESERVE_BYTES, check_disk_space

    p = req.protocol.protocol
    start = dt.datetime.now(dt.UTC)
    run_id = make_run_id(p.batch.name, start)
    check_output_folder(req.out_dir)
    expected = run_file_bytes(p, req.lab.lab, through_drivers=req.through_drivers)
    check_disk_space(req.out_dir, expected + DEFAULT_RESERVE_BYTES)
    rig = build_rig(
        p,
        req.lab.lab,
        seed=req.seed,
        through_drivers=req.through_drivers,
        time_scale=req.time_scale,
    )
    return run_on_rig(
        req, rig, run_id, start, expected, reporter, out, meter_factory, on_end, stage_claim
    )


def check_output_folder(out_dir: Path) -> None:
    """Create ``out_dir`` if needed and make sure files can be created in it; a
    :class:`UserError` (one line) otherwise, before anything is touched."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out_dir, prefix=".labctl-write-test-"):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise UserError(
            f"{out_dir}: cannot write run files there ({why}); choose another --out"
        ) from None


def run_on_rig(
    req: RunRequest,
    rig: Rig,
    run_id: str,
    start: dt.datetime,
    expected_bytes: int,
    reporter: Reporter,
    out: TextIO,
    meter_factory: MeterFactory | None,
    on_end: Callable[[RunEnd], None] | None = None,
    stage_claim: Claim | None = None,
    resume: ResumeSpec | None = None,
) -> int:
    """Run ``req`` on a built ``rig`` into run ``run_id`` (a new file, or with ``resume``
    the interrupted one, continued); closes everything whatever happens and returns the
    exit code. ``start`` is the run's UTC time now (the progress file's clock)."""
    from labctl.estimate_meter import EstimateMeter
    from labctl.plan import RigTiming, make_plan
    from labctl.store import RunFileError, RunWriter

    p = req.protocol.protocol
    signals = _Signals()
    if stage_claim is not None:
        signals.on_first = lambda: _report_when_halted(signals, stage_claim, rig)
    engine: Engine | None = None
    writer: RunWriter | None = None
    publisher: ProgressPublisher | None = None
    status: RunStatus = "failed"
    reason, code = "", 1
    halted = False
    device_fault = False
    with signals.installed():
        try:
            # Connect first: the run file records the identities the devices report.
            _connect_devices(rig)
            if resume is None:
                writer = RunWriter(
                    run_id,
                    req.out_dir,
                    req.protocol.text,
                    _provenance(req, rig),
                    p.drum.count,
                    expected_bytes=expected_bytes,
                )
            else:
                writer = RunWriter.reopen(resume.path, continue_avalanche=resume.continue_avalanche)
            meter = (meter_factory or EstimateMeter)(p, rig)
            if isinstance(meter, EstimateMeter):
                meter.overlay_dir = Path(writer.run_dir)  # overlay-zero/-latest.png
            full_plan = make_plan(p, RigTiming.for_lab(req.lab.lab), _frame_bytes(req))
            plan = full_plan if resume is None else resume.plan
            calibration = resume.tracker_calibration if resume is not None else None
            if calibration is not None and isinstance(meter, EstimateMeter):
                meter.restore(calibration)
            publisher = _publisher(req, rig, writer, run_id, start, plan, full_plan)
            if resume is not None and resume.continue_avalanche:
                publisher.resumed(resume.avalanche, resume.rejoin.tilt_end_utc)
            publisher.start()
            recorder = StoreRecorder(
                writer,
                rig.clock.now_s,
                publisher,
                np.asarray(full_plan.record_frame_times_s),
                avalanche=resume.avalanche if resume is not None else 0,
            )
            reporter = PublishingReporter(reporter, publisher)
            engine = Engine(
                req.protocol,
                rig.stage,
                rig.camera,
                rig.clock,
                meter,
                recorder,
                reporter,
                options=EngineOptions(keep_awake_s=req.lab.lab.camera.keep_awake_s),
                wall_start_utc=start,
                truth=rig.truth,
                plan=plan,
                rejoin=resume.rejoin if resume is not None else None,
            )
            signals.engine = engine
            outcome = engine.run()
            # The engine returns only when every step ran; stops and failures raise.
            status, reason, code = "completed", outcome.reason, 0
        except Interrupted as exc:
            step = engine.step_name if engine is not None else "connect"
            status = "aborted"
            reason = f"interrupted by {exc.signal_name} during {step}"
            code = EXIT_SIGINT if exc.signal_name == "SIGINT" else EXIT_SIGTERM
        except Exception as exc:
            step = engine.step_name if engine is not None else "connect"
            status = "failed"
            reason = f"{type(exc).__name__} during {step}: {exc}"
            code = 1
            device_fault = isinstance(exc, DeviceError) and not isinstance(exc, STAGE_REFUSALS)
            if not isinstance(exc, DeviceError | RunFileError | UserError):
                _write_crash(req.out_dir / run_id, exc)
        finally:
            signals.closing = True
            note = ""
            if status != "completed":
                halted = _halt(engine, rig)
                why = f" ({engine.stop_error})" if engine is not None and engine.stop_error else ""
                note = "; stage stop sent" if halted else f"; stage stop FAILED{why}"
            elif engine is not None:
                engine.wait_halted()
            if stage_claim is not None and signals.count:
                signals.join_reporter()
                stage_claim.report_stopped(rig.stage)  # if the reporter could not
            if writer is not None and not writer.closed:
                with contextlib.suppress(Exception):
                    _record_camera(writer, rig)
                with contextlib.suppress(Exception):
                    writer.event(
                        rig.clock.now_s(), "end", _end_message(status, reason, note, engine, rig)
                    )
                with contextlib.suppress(RunFileError):
                    writer.close(status, reason)
            if publisher is not None:
                publisher.close(status, reason)
            notice = Notice(status, run_id, status, reason, req.out_dir / f"{run_id}.h5")
            for problem in send_notice(req.lab.lab.notify, notice):
                print(f"labctl run: {problem}", file=sys.stderr)
            rig.close()
            _write_device_logs(
                rig, req.out_dir / run_id, resume.log_prefix if resume is not None else ""
            )
    path = req.out_dir / f"{run_id}.h5"
    if status == "completed":
        print(f"run completed: {path}", file=out)
    else:
        stage = "stage halted" if halted else "stage stop FAILED: check the stage"
        where = f"; run file {path}" if path.exists() else ""
        if device_fault and path.exists() and writer is not None and writer.committed_frames:
            where += f"; once the device is back: labctl resume {path} --lab {req.lab.source}"
        print(f"labctl run: {status}: {_one_line(reason)}; {stage}{where}", file=sys.stderr)
    if on_end is not None:
        on_end(RunEnd(path, status, reason, code))
    return code


def _record_camera(writer: RunWriter, rig: Rig) -> None:
    """The camera backend's last events and its counters, into the run file's events."""
    for e in rig.camera.pop_events():
        writer.event(rig.clock.now_s(), "camera", f"{e.kind}: {e.message}")
    counters = rig.camera.counters()
    if counters:
        text = ", ".join(f"{k}={v}" for k, v in counters.items())
        writer.event(rig.clock.now_s(), "camera", f"counters: {text}")


def _publisher(
    req: RunRequest,
    rig: Rig,
    writer: RunWriter,
    run_id: str,
    start: dt.datetime,
    plan: Plan,
    full_plan: Plan,
) -> ProgressPublisher:
    """The progress file of this run: the plan's steps give the ETA; run times are on the
    rig's clock counted from the wall time the run began."""
    p = req.protocol.protocol
    t0 = rig.clock.now_s()

    def run_now() -> dt.datetime:
        return start + dt.timedelta(seconds=rig.clock.now_s() - t0)

    run_file = req.out_dir / f"{run_id}.h5"
    return ProgressPublisher(
        Path(writer.run_dir),
        run_id,
        heartbeat_s=req.lab.lab.monitor.heartbeat_s,
        frames_total=sum(s.captures for s in full_plan.steps if s.name == "record"),
        n_avalanches=len(p.tilt.angles_deg),
        planned_steps=[(s.avalanche, s.name, s.duration_s) for s in plan.steps],
        run_now=run_now,
        on_beat=_disk_watch(req.lab.lab.notify, req.out_dir, run_id, run_file),
    )


def _report_when_halted(signals: _Signals, claim: Claim, rig: Rig) -> threading.Thread:
    """Once the engine's stop went out, report the stage at rest to whoever asked."""

    def report() -> None:
        engine = signals.engine
        if engine is not None:
            engine.wait_halted(REPORT_WAIT_S)
        claim.report_stopped(rig.stage)

    thread = threading.Thread(target=report, name="labctl-stop-report", daemon=True)
    thread.start()
    return thread


def _disk_watch(
    section: NotifySection | None, out_dir: Path, run_id: str, run_file: Path
) -> Callable[[], None] | None:
    """A check, run at every heartbeat, that sends ``disk_low`` once when the output
    folder's free space falls below the lab's ``notify.disk_low_bytes``."""
    if section is None or "disk_low" not in section.events:
        return None
    sent = False

    def check() -> None:
        nonlocal sent
        if sent:
            return
        try:
            free = shutil.disk_usage(out_dir).free
        except OSError:
            return
        if free < section.disk_low_bytes:
            sent = True
            why = (
                f"{free / 1e9:.2f} GB free in {out_dir} (below {section.disk_low_bytes / 1e9:g} GB)"
            )
            send_notice(section, Notice("disk_low", run_id, "running", why, run_file))

    return check


def _connect_devices(rig: Rig) -> None:
    """Connect the stage and the camera, each tried up to :data:`CONNECT_ATTEMPTS` times
    (a lost or garbled reply during the handshake is not the end of a run)."""
    for connect in (rig.stage.connect, rig.camera.connect):
        for attempt in range(1, CONNECT_ATTEMPTS + 1):
            try:
                connect()
                break
            except STAGE_REFUSALS:
                raise
            except DeviceError:
                if attempt == CONNECT_ATTEMPTS:
                    raise


def _halt(engine: Engine | None, rig: Rig) -> bool:
    """Stop the stage (the engine's stop if there is an engine); True if a stop went out."""
    if engine is not None:
        engine.halt()
        return engine.wait_halted()
    try:
        rig.stage.stop()
    except DeviceError:
        return False
    return True


def _end_message(status: str, reason: str, note: str, engine: Engine | None, rig: Rig) -> str:
    """The run file's last event: how it ended, the frames, the faults injected."""
    text = f"{status}: {reason}{note}"
    if engine is not None:
        text += f"; frames captured {engine.frames_captured}, recorded {engine.frames_recorded}"
    faults = rig.faults_injected()
    if faults:
        text += "; faults injected: " + ", ".join(f"{k} {v}" for k, v in sorted(faults.items()))
    return text


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _write_device_logs(rig: Rig, side_dir: Path, prefix: str = "") -> None:
    """Write what the simulated devices logged into the run's side folder (if it exists),
    each file named with ``prefix`` (a resumed run keeps the original run's logs)."""
    if not side_dir.is_dir():
        return
    for name, produce in rig.logs.items():
        with contextlib.suppress(OSError):
            (side_dir / f"{prefix}{name}").write_text(produce())


def _write_crash(side_dir: Path, exc: BaseException) -> None:
    """Keep the traceback of an unexpected error beside the run file (crash.txt)."""
    with contextlib.suppress(Exception):
        side_dir.mkdir(parents=True, exist_ok=True)
        (side_dir / "crash.txt").write_text(
            "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        )


def _frame_bytes(req: RunRequest) -> int:
    return frame_bytes_for(req.protocol.protocol, req.lab.lab, req.through_drivers)


def frame_bytes_for(p: Protocol, lab: Lab, through_drivers: bool = False) -> int:
    """Expected size of one frame of ``p`` on ``lab``, bytes."""
    from labctl.plan import frame_bytes_estimate

    simulated = lab.simulated or through_drivers
    return frame_bytes_estimate(p.camera.image_quality, simulated, lab.sim.render_scale)


def run_file_bytes(p: Protocol, lab: Lab, *, through_drivers: bool = False) -> int:
    """The store's estimate of the run file of ``p`` on ``lab``, bytes (every planned
    frame, the zero frames included; the disk reserve comes on top)."""
    from labctl.store import estimate_run_bytes

    n_av = len(p.tilt.angles_deg)
    n_frames = (p.record.frames + 1) * n_av
    frame_bytes = frame_bytes_for(p, lab, through_drivers)
    return estimate_run_bytes(n_frames, frame_bytes, p.drum.count, n_avalanches=n_av)
