"""The devices a lab file names, assembled into a rig: pick the backends, give them a clock.

:func:`open_stage` and :func:`open_camera` give single devices for the operator commands;
:func:`build_rig` gives everything a run needs (stage, camera, clock and, for simulated
rigs, the truth stored beside the estimates). Every backend is built from its own lab-file
section by the registry in :mod:`labctl.backends`; this module only picks and assembles.

Four kinds of rig:

* **real** — C-867 via pipython on the lab's serial port, Nikon via python-gphoto2; wall
  clock;
* **sim** — the simulated stage and camera on a virtual clock (a 48 h run takes seconds);
* **emulated-c867** — stage backend ``c867-emulator``: the real C-867 driver talking GCS
  over a pty (or localhost TCP) to the C-867 emulator, which the run starts itself, and the
  simulated camera; one scaled clock (``time_scale``) shared by the world and the emulator;
* **through drivers** — the real drivers talking to simulated hardware: pipython ↔ pty ↔
  the C-867 emulator, python-gphoto2 ↔ libgphoto2's virtual camera ↔ the renderer, on a
  scaled clock shared by the world and the emulator.

The lab file's ``[faults]`` sections go to the devices they describe (``[faults.camera]``
to the simulated camera, ``[faults.c867]`` to the emulated or simulated C-867). A rig counts
the faults its devices injected (:meth:`Rig.faults_injected`) and keeps what they logged
(:attr:`Rig.logs`) for the run's side folder.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, TextIO

from drivers.camera import Camera
from drivers.stage import Stage
from labctl.backends import (
    CAMERAS,
    STAGES,
    Built,
    Context,
    Truth,
    simulated_bench,
)
from labctl.backends import serve_emulator as _serve
from labctl.clock import Clock, ScaledClock, VirtualClock, WallClock
from labctl.errors import UserError
from labctl.lab import Lab
from labctl.protocol import Protocol

RigKind = Literal["real", "sim", "emulated-c867", "through-drivers"]


@dataclass
class Rig:
    """The devices of one run and what must be closed afterwards."""

    stage: Stage
    camera: Camera
    clock: Clock
    kind: RigKind
    closers: list[Callable[[], None]] = field(default_factory=list)
    truth: Truth | None = None
    """Simulated rigs: the world's true θ (degrees) at the moment a frame was taken."""
    logs: dict[str, Callable[[], str]] = field(default_factory=dict)
    """What simulated devices logged: file name → text, written into the run's side
    folder when the run ends (``c867-emulator.jsonl``)."""
    fault_counters: list[Callable[[], dict[str, int]]] = field(default_factory=list)
    time_scale: float | None = None
    """Scaled-clock rigs: clock seconds per real second."""
    emulator_port: str | None = None
    """Emulated C-867: the pty path or TCP port it was served on."""

    def faults_injected(self) -> dict[str, int]:
        """Faults injected so far from the lab's ``[faults]`` section, by kind."""
        total: Counter[str] = Counter()
        for count in self.fault_counters:
            total.update(count())
        return dict(total)

    def close(self) -> None:
        """Close the devices and everything started for them (emulators, feeders)."""
        for closer in reversed(self.closers):
            with contextlib.suppress(Exception):
                closer()
        self.closers.clear()


def _kind(lab: Lab, through_drivers: bool) -> RigKind:
    if through_drivers:
        if lab.faults.camera is not None:
            raise UserError(
                f"{lab.lab.name}: faults.camera applies to the simulated camera, not to the "
                "virtual camera of --through-drivers"
            )
        return "through-drivers"
    if not lab.simulated:
        return "real"
    if lab.camera.backend != "sim" or lab.stage.backend not in ("sim", "c867-emulator"):
        raise UserError(
            f"{lab.lab.name}: mixing simulated and real devices is not supported "
            "(stage sim or c867-emulator with camera sim, or both real)"
        )
    return "emulated-c867" if lab.stage.backend == "c867-emulator" else "sim"


@dataclass(frozen=True)
class SimHistory:
    """What a simulated rig replays to continue an interrupted run: its clock starts at
    ``start_s``, its axis makes the run's ``moves`` (``(t0_s, start_deg, target_deg,
    speed_deg_s)``) again, so the drum world evolves as it did, and the clock then jumps
    to ``resume_s``; the controller comes back powered (servo on, referenced)."""

    start_s: float
    resume_s: float
    moves: tuple[tuple[float, float, float, float], ...]


def _clock(kind: RigKind, time_scale: float, start_s: float = 0.0) -> Clock:
    if kind == "real":
        return WallClock()
    if kind == "sim":
        return VirtualClock(start_s)
    if not math.isfinite(time_scale) or time_scale <= 0:
        raise UserError(f"--time-scale must be > 0, got {time_scale}")
    return ScaledClock(time_scale, start_s)


def build_rig(
    p: Protocol,
    lab: Lab,
    *,
    seed: int = 0,
    through_drivers: bool = False,
    time_scale: float = 100.0,
    history: SimHistory | None = None,
) -> Rig:
    """The devices for a run of ``p`` on ``lab`` (not yet connected); with ``history``, a
    simulated rig rebuilt where an interrupted run left it (see :class:`SimHistory`)."""
    kind = _kind(lab, through_drivers)
    clock = _clock(kind, time_scale, history.start_s if history is not None else 0.0)
    bench = simulated_bench(p, lab, clock, seed) if kind != "real" else None
    if history is not None and bench is not None:
        bench.axis.replay(history.moves)
        if isinstance(clock, VirtualClock | ScaledClock):
            clock.advance_s(max(0.0, history.resume_s - clock.now_s()))
    powered = history is not None and bench is not None
    ctx = Context(lab, clock, bench, through_drivers, powered)
    stage = STAGES["c867-emulator" if through_drivers else lab.stage.backend](ctx)
    try:
        camera = CAMERAS["vcamera" if through_drivers else lab.camera.backend](ctx)
    except BaseException:
        for closer in reversed(stage.closers):
            with contextlib.suppress(Exception):
                closer()
        raise
    parts: tuple[Built[Stage], Built[Camera]] = (stage, camera)
    return Rig(
        stage.device,
        camera.device,
        clock,
        kind,
        closers=[c for part in parts for c in part.closers],
        truth=camera.truth,
        logs={name: log for part in parts for name, log in part.logs.items()},
        fault_counters=[f for part in parts if (f := part.faults_injected) is not None],
        time_scale=time_scale if kind in ("emulated-c867", "through-drivers") else None,
        emulator_port=stage.emulator_port,
    )


def open_stage(lab: Lab, clock: Clock | None = None) -> Stage:
    """The stage of ``lab`` alone (operator commands)."""
    if lab.stage.backend == "c867-emulator":
        raise UserError(
            f"{lab.lab.name}: the emulated C-867 exists only during a run; for stage "
            "commands serve one with `labctl emulate c867 --pty` and give its port to a lab "
            'file with stage.backend = "c867"'
        )
    simulated = lab.stage.backend == "sim"
    clock = clock or (VirtualClock() if simulated else WallClock())
    bench = simulated_bench(None, lab, clock, 0) if simulated else None
    return STAGES[lab.stage.backend](Context(lab, clock, bench)).device


def open_camera(lab: Lab, clock: Clock | None = None) -> Camera:
    """The camera of ``lab`` alone (operator commands).

    The simulated camera looks at a default sample (12 drums of 2.68 µm beads, flat piles)
    on its own virtual clock.
    """
    simulated = lab.camera.backend == "sim"
    clock = clock or (VirtualClock() if simulated else WallClock())
    bench = simulated_bench(None, lab, clock, 0) if simulated else None
    return CAMERAS[lab.camera.backend](Context(lab, clock, bench)).device


def serve_emulator(mode: str, tcp_port: int | None, out: TextIO) -> int:
    """``labctl emulate c867``: serve an emulated C-867 on the wall clock until interrupted."""
    return _serve(mode, tcp_port, out, WallClock())
