"""``labctl stage info|reference|move|stop``: the operator's stage commands, each the owner.

Every command but ``stop`` claims the stage first (:mod:`labctl.ownership`); a second
process is refused before it opens the port. ``info`` only reads; ``reference`` and
``move`` make the axis ready (:meth:`~drivers.stage.Stage.make_ready`) and say so before a
reference move. Ctrl-C or SIGTERM (also what ``labctl stage stop`` of another process
sends) halts the stage at once from a helper thread, the command leaves at its next wait
on the clock without commanding further motion, stops again on its way out, reports the
stage at rest to whoever asked (:meth:`~labctl.ownership.Claim.report_stopped`), prints
one line and exits 130 (SIGINT) or 143 (SIGTERM).

``stop`` always works: with no owner it claims the stage, connects (which only reads) and
sends the stop (HLT, #24 as fallback); while another labctl process owns the stage it asks
that process to halt and exits 0 once the owner reports the stage at rest.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO

from labctl import ownership
from labctl.clock import Clock, WallClock
from labctl.errors import UserError

if TYPE_CHECKING:  # the device stack loads after the claim: a refusal comes at once
    from drivers.stage import Stage
    from labctl.lab import LoadedLab

EXIT_SIGINT = 130
EXIT_SIGTERM = 143


class _Interrupted(BaseException):
    def __init__(self, signal_name: str) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name


class _StopOnSignal:
    """SIGINT/SIGTERM → the stage stop from a helper thread, at once; the command itself
    leaves at its next wait on :attr:`clock` (a safe point: no exchange under way)."""

    def __init__(self, base: Clock) -> None:
        self.base = base
        self.stage: Stage | None = None
        self.signal_name: str | None = None
        self._count = 0
        self._halt: threading.Thread | None = None

    # The clock the stage waits on: a pending signal is raised between two polls.
    def now_s(self) -> float:
        return self.base.now_s()

    def sleep_s(self, duration_s: float) -> None:
        self.checkpoint()
        self.base.sleep_s(duration_s)
        self.checkpoint()

    def checkpoint(self) -> None:
        """Raise the pending signal, if any."""
        if self.signal_name is not None:
            raise _Interrupted(self.signal_name)

    def _halt_now(self) -> None:
        from drivers.errors import DeviceError

        stage = self.stage
        if stage is not None:
            # A failure here is not the end: the way out stops again and reports.
            with contextlib.suppress(DeviceError):
                stage.stop()

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self._count += 1
        if self._count == 1:
            self.signal_name = signal.Signals(signum).name
            self._halt = threading.Thread(target=self._halt_now, name="labctl-halt", daemon=True)
            self._halt.start()
            return
        if self._halt is not None:
            self._halt.join(1.0)
        sys.stderr.write("labctl stage: second signal, exiting now: check the stage\n")
        sys.stderr.flush()
        os._exit(EXIT_SIGINT if signum == signal.SIGINT else EXIT_SIGTERM)

    @contextmanager
    def installed(self) -> Iterator[None]:
        previous = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            if self._halt is not None:
                self._halt.join(2.0)
            for s, handler in previous.items():
                signal.signal(s, handler)


def run(
    args: argparse.Namespace,
    load: Callable[[], LoadedLab],
    out: TextIO,
    command_line: str,
) -> int:
    """Run one stage command on the lab ``load()`` gives; returns the exit code."""
    if args.action == "stop":
        if not getattr(args, "sim", False):
            code = _stop_first(args.lab, out)
            if code is not None:
                return code
        return _stop(load(), out, command_line)
    from drivers.errors import DeviceError

    lab = load().lab
    device = ownership.stage_device(lab.stage)
    guard = _StopOnSignal(WallClock() if device is not None else _sim_clock())
    with _claimed(device, command_line) as claim, guard.installed():
        from labctl.rig import open_stage  # after the claim: a refusal comes at once

        stage = open_stage(lab, guard)
        if args.action == "move":  # refuse an unsafe move before anything reaches the stage
            stage.motion.check_target(args.angle_deg)
            stage.motion.resolve_speed(args.speed_deg_s)
        guard.stage = stage
        try:
            stage.connect()
            try:
                _act(args, stage, guard, out)
            except _Interrupted as exc:
                return _interrupted(exc.signal_name, stage, claim, guard.base)
            except BaseException:
                with contextlib.suppress(DeviceError):
                    stage.stop()
                raise
            if guard.signal_name is not None:
                return _interrupted(guard.signal_name, stage, claim, guard.base)
        finally:
            stage.close()
    return 0


def _sim_clock() -> Clock:
    from labctl.clock import VirtualClock

    return VirtualClock()


@contextmanager
def _claimed(device: ownership.Device | None, command: str) -> Iterator[ownership.Claim | None]:
    if device is None:
        yield None
        return
    with ownership.claim(device, command) as held:
        yield held


def _act(args: argparse.Namespace, stage: Stage, guard: _StopOnSignal, out: TextIO) -> None:
    if args.action == "info":
        ident = stage.identity().as_dict()
        state: dict[str, Any] = {
            "referenced": stage.is_referenced(),
            "servo_on": stage.servo_on(),
            "position_deg": stage.position_deg(),
            "soft_limits_deg": [stage.limits.min_deg, stage.limits.max_deg],
            "max_speed_deg_s": stage.limits.max_speed_deg_s,
        }
        if getattr(args, "json", False):
            json.dump({"identity": ident, **state}, out, indent=2)
            out.write("\n")
            return
        info = {**{f"identity.{k}": v for k, v in ident.items() if v}, **state}
        for k, v in info.items():
            print(f"{k:<22} {v}", file=out)
        return
    guard.checkpoint()
    ready = stage.make_ready(
        force_reference=True if args.action == "reference" else None,
        notify=lambda line: _notice(line, guard, out),
    )
    if ready.referenced_now:
        print(f"referenced; position {ready.position_deg:.4f} deg", file=out)
    if args.action == "move":
        guard.checkpoint()
        stage.move_to(args.angle_deg, args.speed_deg_s)
        stage.wait_on_target()
        print(f"on target at {stage.position_deg():.4f} deg", file=out)


def _notice(line: str, guard: _StopOnSignal, out: TextIO) -> None:
    print(line, file=out, flush=True)
    guard.checkpoint()  # asked to stop meanwhile: no reference move


def _interrupted(
    signal_name: str, stage: Stage, claim: ownership.Claim | None, clock: Clock
) -> int:
    """Stopped by a signal: stop again, confirm the stage at rest (waiting on ``clock``),
    report it to whoever asked, print one line; returns the exit code."""
    from drivers.errors import DeviceError

    if claim is not None:
        report = claim.report_stopped(stage, clock)
        ok, message = report.ok, report.message
    else:
        try:
            stage.stop()
            ok, message = True, f"stopped at {stage.position_deg():.4f} deg"
        except DeviceError as exc:
            ok, message = False, f"stop not confirmed: {exc}"
    what = f"stage {message}" if ok else f"{message}: check the stage"
    print(f"labctl stage: interrupted by {signal_name}; {what}", file=sys.stderr)
    return EXIT_SIGINT if signal_name == "SIGINT" else EXIT_SIGTERM


def _stop_first(lab_arg: str | None, out: TextIO) -> int | None:
    """``stage stop`` before the lab file is fully loaded: when the stage it names is owned
    by another labctl process, have the owner halt it at once. None: no owner found."""
    for device in ownership.explicit_devices(lab_arg):
        owner = ownership.owner_of(device) if device.kind == "stage" else None
        if owner is not None and owner.pid > 0:
            return _stop_by_owner(device, owner, out)
    return None


def _stop_by_owner(device: ownership.Device, owner: ownership.Owner, out: TextIO) -> int | None:
    """Ask ``owner`` to halt the stage; 0 once it reported the stage at rest, None when it
    let go of the stage without a report (the caller then stops it itself)."""
    report = ownership.request_stop(device, owner)
    if report is None:
        return None
    who = f"by its owner, pid {owner.pid} ({owner.command})"
    if not report.ok:
        raise UserError(f"stage stop {who} failed: {report.message}")
    print(f"stage {report.message} {who}", file=out)
    return 0


def _stop(loaded: LoadedLab, out: TextIO, command_line: str) -> int:
    lab = loaded.lab
    device = ownership.stage_device(lab.stage)
    held: ownership.Claim | None = None
    for attempt in range(3 if device is not None else 0):
        assert device is not None
        try:
            held = ownership.claim(device, command_line)
            break
        except ownership.DeviceInUseError as busy:
            if busy.owner is None or busy.owner.pid <= 0 or attempt == 2:
                raise
            code = _stop_by_owner(device, busy.owner, out)
            if code is not None:
                return code
    try:
        from labctl.rig import open_stage

        stage = open_stage(lab)
        with stage:
            stage.stop()
            stage.motion.wait_until(
                lambda: not stage.is_moving(),
                stage.clock,
                ownership.AT_REST_TIMEOUT_S,
                "the stage at rest",
            )
            print(f"stopped at {stage.position_deg():.4f} deg", file=out)
    finally:
        if held is not None:
            held.release()
    return 0
