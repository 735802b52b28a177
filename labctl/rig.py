"""Build the devices a lab file names: the one place :mod:`labctl` reaches into simulators.

:func:`open_stage` and :func:`open_camera` give single devices for the operator commands;
:func:`build_rig` gives everything a run needs (stage, camera, clock and, for simulated
rigs, the world whose truth is stored beside the estimates). Simulator modules are
imported lazily, only when a simulated backend is asked for.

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

The lab file's ``[faults]`` section is applied here: ``[faults.camera]`` to the simulated
camera, ``[faults.c867]`` to the emulated controller (each struck command arms the fault
before the controller answers it, so a run strikes the same commands every time). A rig
counts the faults it injected (:attr:`Rig.faults_injected`) and keeps the emulator's line
log (:attr:`Rig.logs`) for the run's side folder.
"""

from __future__ import annotations

import contextlib
import json
import math
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Camera, Frame
from drivers.stage import Stage
from labctl.clock import Clock, ScaledClock, VirtualClock, WallClock
from labctl.errors import UserError
from labctl.lab import C867Faults, CameraFaults, Lab
from labctl.protocol import Protocol

if TYPE_CHECKING:
    from simulators.c867 import C867Emulator
    from simulators.faults import C867Faults as SimC867Faults
    from simulators.faults import CameraFaults as SimCameraFaults
    from simulators.sim_camera import SimCamera
    from simulators.world import World

FloatArray = NDArray[np.float64]


@dataclass
class Rig:
    """The devices of one run and what must be closed afterwards."""

    stage: Stage
    camera: Camera
    clock: Clock
    kind: str
    """"real", "sim" or "through-drivers"."""
    world: World | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)
    truth: Callable[[Frame], FloatArray | None] | None = None
    """Simulated rigs: the world's true θ (degrees) at the moment a frame was rendered."""
    logs: dict[str, Callable[[], str]] = field(default_factory=dict)
    """What simulated devices logged: file name → text, written into the run's side
    folder when the run ends (``c867-emulator.jsonl``)."""
    fault_counters: list[Callable[[], dict[str, int]]] = field(default_factory=list)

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


def _c867_options(lab: Lab, clock: Clock) -> dict[str, Any]:
    """The C-867 driver's settings from the lab file, whatever the link."""
    s = lab.stage
    return {
        "limits": s.limits(),
        "clock": clock,
        "reply_timeout_s": s.reply_timeout_s,
        "force_reference": s.force_reference,
    }


def real_stage(lab: Lab, clock: Clock) -> Stage:
    """The C-867 driver configured from the lab file (no connection yet)."""
    from drivers.pi_c867 import C867Stage

    s = lab.stage
    if s.backend == "c867":
        return C867Stage(s.port, baudrate=s.baud, **_c867_options(lab, clock))
    return C867Stage(host=s.host, tcp_port=s.tcp_port, **_c867_options(lab, clock))


def require_gphoto2() -> None:
    """A one-line :class:`UserError` unless python-gphoto2 can be imported.

    The binding comes with the ``camera`` extra (it has wheels for Linux and some macOS
    builds, none for Windows), so that analysis laptops install labctl without it."""
    import importlib.util

    if importlib.util.find_spec("gphoto2") is None:
        raise UserError(
            "camera backend gphoto2 needs python-gphoto2, which is not installed: "
            "pip install 'labctl[camera]'"
        )


def _nikon(lab: Lab, clock: Clock) -> Camera:
    """The gphoto2 camera configured from the lab file (no connection yet)."""
    from drivers.nikon import NikonCamera

    require_gphoto2()

    c = lab.camera
    return NikonCamera(
        accept_models=(c.model,),
        serial=c.serial or None,
        clock=clock,
        session_capture_limit=c.session_capture_limit,
    )


def open_stage(lab: Lab, clock: Clock | None = None) -> Stage:
    """The stage of ``lab`` alone (operator commands)."""
    if lab.stage.backend == "sim":
        from simulators.sim_stage import SimStage

        stage = SimStage(
            clock or VirtualClock(),
            lab.stage.limits(),
            reference_duration_s=lab.sim.reference_duration_s,
        )
        stage.force_reference = lab.stage.force_reference
        return stage
    if lab.stage.backend == "c867-emulator":
        raise UserError(
            f"{lab.lab.name}: the emulated C-867 exists only during a run; for stage "
            "commands serve one with `labctl emulate c867 --pty` and give its port to a lab "
            'file with stage.backend = "c867"'
        )
    return real_stage(lab, clock or WallClock())


def _sample_config(p: Protocol) -> Any:
    from simulators.world import SampleConfig

    return SampleConfig(
        diameter_m=p.batch.diameter_um * 1e-6,
        diameter_sd_m=p.batch.diameter_sd_um * 1e-6,
        delta_rho_kg_m3=p.delta_rho_kg_m3,
        temperature_k=p.batch.temperature_k,
        viscosity_pa_s=p.batch.viscosity_pa_s,
        alpha=p.model.alpha,
        theta_c_deg=p.theta_c_deg,
        tau_prefactor=p.model.tau_prefactor,
        tau_fast_s=p.model.tau_fast_s,
        n_fast=p.model.n_fast,
        drum_diameter_m=p.drum.diameter_um * 1e-6,
        fill_fraction=p.drum.fill_fraction,
        n_drums=p.drum.count,
        scatter_fraction=p.model.scatter_fraction,
    )


def _world(sample: Any, lab: Lab, clock: Clock, seed: int) -> tuple[Any, Any, Any]:
    """(kinematics, world, renderer) of a simulated sample (a ``SampleConfig``)."""
    from simulators.kinematics import AxisKinematics
    from simulators.render import RenderConfig, Renderer
    from simulators.world import World

    s = lab.stage
    axis = AxisKinematics(clock, 0.0, s.acceleration_deg_s2, s.deceleration_deg_s2)
    world = World(sample, axis, clock, seed)
    renderer = Renderer(
        world, RenderConfig(scale=lab.sim.render_scale, roll_deg=lab.sim.camera_roll_deg)
    )
    return axis, world, renderer


def build_rig(
    p: Protocol,
    lab: Lab,
    *,
    seed: int = 0,
    through_drivers: bool = False,
    time_scale: float = 100.0,
) -> Rig:
    """The devices for a run of ``p`` on ``lab`` (not yet connected)."""
    if through_drivers:
        if lab.faults.camera is not None:
            raise UserError(
                f"{lab.lab.name}: faults.camera applies to the simulated camera, not to the "
                "virtual camera of --through-drivers"
            )
        return _through_drivers_rig(p, lab, seed, time_scale)
    if not lab.simulated:
        return _real_rig(lab)
    if lab.camera.backend != "sim" or lab.stage.backend not in ("sim", "c867-emulator"):
        raise UserError(
            f"{lab.lab.name}: mixing simulated and real devices is not supported "
            "(stage sim or c867-emulator with camera sim, or both real)"
        )
    if lab.stage.backend == "c867-emulator":
        return _emulated_c867_rig(p, lab, seed, time_scale)
    return _sim_rig(p, lab, seed)


def _scaled_clock(time_scale: float) -> ScaledClock:
    if not math.isfinite(time_scale) or time_scale <= 0:
        raise UserError(f"--time-scale must be > 0, got {time_scale}")
    return ScaledClock(time_scale)


def _camera_faults(section: CameraFaults | None) -> SimCameraFaults:
    from simulators.faults import CameraFaults as SimCameraFaults

    return SimCameraFaults.from_section(section.model_dump() if section is not None else {})


def _c867_faults(section: C867Faults | None) -> SimC867Faults | None:
    from simulators.faults import C867Faults as SimC867Faults

    return SimC867Faults.from_section(section.model_dump()) if section is not None else None


def _sim_camera(
    renderer: Any, clock: Clock, lab: Lab
) -> tuple[SimCamera, Callable[[], dict[str, int]]]:
    """The simulated camera with the lab's camera faults, and a counter of those struck."""
    from simulators.sim_camera import SimCamera

    faults = _camera_faults(lab.faults.camera)
    camera = SimCamera(
        renderer,
        clock,
        jpeg_quality=lab.sim.jpeg_quality,
        latency_s=lab.sim.capture_latency_s,
        faults=faults,
    )

    return camera, camera.faults_injected


def _emulator(
    clock: Clock, axis: Any, lab: Lab, faults: C867Faults | None
) -> tuple[C867Emulator, Callable[[], dict[str, int]]]:
    """A C-867 emulator on ``axis`` that strikes the lab's C-867 faults (not started)."""
    from simulators.c867 import C867Emulator
    from simulators.c867_model import C867Config

    emulator = C867Emulator(
        clock,
        kinematics=axis,
        config=C867Config(reference_duration_s=lab.sim.reference_duration_s),
        faults=_c867_faults(faults),
    )
    return emulator, emulator.faults_injected


def _emulator_log(emulator: C867Emulator) -> str:
    return "".join(
        json.dumps({"clock_s": e.clock_s, "wall_s": e.wall_s, "dir": e.direction, "text": e.text})
        + "\n"
        for e in emulator.log()
    )


def _real_rig(lab: Lab) -> Rig:
    clock = WallClock()
    camera = _nikon(lab, clock)
    stage = real_stage(lab, clock)
    return Rig(stage, camera, clock, "real", closers=[camera.close, stage.close])


def _sim_rig(p: Protocol, lab: Lab, seed: int) -> Rig:
    from simulators.sim_stage import SimStage

    clock = VirtualClock()
    axis, world, renderer = _world(_sample_config(p), lab, clock, seed)
    stage = SimStage(
        clock,
        lab.stage.limits(),
        kinematics=axis,
        reference_duration_s=lab.sim.reference_duration_s,
        faults=_c867_faults(lab.faults.c867),
    )
    stage.force_reference = lab.stage.force_reference
    camera, camera_faults = _sim_camera(renderer, clock, lab)
    return Rig(
        stage,
        camera,
        clock,
        "sim",
        world=world,
        closers=[camera.close, stage.close],
        truth=lambda frame: world.true_theta_deg(frame.time_s),
        fault_counters=[camera_faults, stage.faults_injected],
    )


def _emulated_c867_rig(p: Protocol, lab: Lab, seed: int, time_scale: float) -> Rig:
    """The C-867 driver over a pty (or TCP) to an emulator on the world's axis; sim camera."""
    from drivers.pi_c867 import C867Stage

    clock = _scaled_clock(time_scale)
    axis, world, renderer = _world(_sample_config(p), lab, clock, seed)
    emulator, wire_faults = _emulator(clock, axis, lab, lab.faults.c867)
    closers: list[Callable[[], None]] = [emulator.close]
    s = lab.stage
    common = _c867_options(lab, clock)
    try:
        if s.emulator_link == "tcp":
            port: str | int = emulator.start_tcp(0)
            stage = C867Stage(host="127.0.0.1", tcp_port=int(port), **common)
        else:
            port = emulator.start_pty()
            stage = C867Stage(str(port), **common)
    except BaseException:
        emulator.close()
        raise
    closers.append(stage.close)
    camera, camera_faults = _sim_camera(renderer, clock, lab)
    closers.append(camera.close)
    return Rig(
        stage,
        camera,
        clock,
        "emulated-c867",
        world=world,
        closers=closers,
        notes={"emulator_port": str(port), "time_scale": time_scale, "emulator": emulator},
        truth=lambda frame: world.true_theta_deg(frame.time_s),
        logs={"c867-emulator.jsonl": lambda: _emulator_log(emulator)},
        fault_counters=[camera_faults, wire_faults],
    )


def _through_drivers_rig(p: Protocol, lab: Lab, seed: int, time_scale: float) -> Rig:
    """pipython ↔ pty ↔ emulator and gphoto2 ↔ vusb ↔ renderer on one scaled clock."""
    from drivers.nikon import NikonCamera
    from drivers.pi_c867 import C867Stage
    from simulators.sim_camera import encode_jpeg
    from simulators.vcamera import VCAMERA_MODEL, VirtualCameraFeeder, vcamera_unavailable_reason

    require_gphoto2()
    reason = vcamera_unavailable_reason()
    if reason is not None:
        raise UserError(f"--through-drivers needs libgphoto2's virtual camera: {reason}")
    clock = _scaled_clock(time_scale)
    axis, world, renderer = _world(_sample_config(p), lab, clock, seed)
    closers: list[Callable[[], None]] = []
    emulator, wire_faults = _emulator(clock, axis, lab, lab.faults.c867)
    closers.append(emulator.close)
    port = emulator.start_pty()
    tmp = tempfile.TemporaryDirectory(prefix="labctl-vcam-")
    closers.append(tmp.cleanup)

    rendered_at: dict[int, float] = {}

    def frame_source() -> bytes:
        t = clock.now_s()
        jpeg = encode_jpeg(renderer.render(t), lab.sim.jpeg_quality)
        rendered_at[feeder.last_seq + 1] = t
        return jpeg

    def truth(frame: Frame) -> FloatArray | None:
        seq = feeder.identify(frame.raw)
        t = rendered_at.pop(seq, None) if seq is not None else None
        return None if t is None else np.asarray(world.true_theta_deg(t), dtype=np.float64)

    slot = max(65536, int(renderer.width_px * renderer.height_px * 1.5))
    feeder = VirtualCameraFeeder(Path(tmp.name), frame_source, slot_bytes=slot)
    camera = NikonCamera(
        accept_models=(VCAMERA_MODEL,),
        environment=feeder.environment(),
        hooks=feeder,
        session_capture_limit=25,
        clock=clock,
        optional_settings=frozenset({"f_number", "iso", "image_quality"}),
    )
    closers.append(camera.close)
    stage = C867Stage(port, link_clock=clock, **_c867_options(lab, clock))
    closers.append(stage.close)
    return Rig(
        stage,
        camera,
        clock,
        "through-drivers",
        world=world,
        closers=closers,
        notes={"emulator_port": port, "time_scale": time_scale, "emulator": emulator},
        truth=truth,
        logs={"c867-emulator.jsonl": lambda: _emulator_log(emulator)},
        fault_counters=[wire_faults],
    )


def open_camera(lab: Lab, clock: Clock | None = None) -> Camera:
    """The camera of ``lab`` alone (operator commands).

    The simulated camera looks at a default sample (12 drums of 2.68 µm beads, flat piles)
    on its own virtual clock.
    """
    if lab.camera.backend == "sim":
        from simulators.world import SampleConfig

        sim_clock = clock or VirtualClock()
        _, _, renderer = _world(SampleConfig(), lab, sim_clock, 0)
        return _sim_camera(renderer, sim_clock, lab)[0]
    return _nikon(lab, clock or WallClock())


def serve_emulator(mode: str, tcp_port: int | None, out: Any) -> int:
    """``labctl emulate c867``: serve an emulated C-867 on the wall clock until interrupted."""
    from simulators.c867 import run_emulator

    return run_emulator(mode, tcp_port, out, WallClock())
