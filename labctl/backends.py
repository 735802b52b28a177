"""The backends a lab file can name, each built from its own section: the one place
:mod:`labctl` reaches into :mod:`simulators`.

:data:`STAGES` and :data:`CAMERAS` map a backend name (``[stage] backend``, ``[camera]
backend``) to the function that builds it. Each builder hands the backend its own lab-file
section (the backend reads the fields it needs: ``C867Stage.from_section``,
``NikonCamera.from_section``, ``SimStage.from_section``, ``SimCamera.from_section``,
``C867Emulator.from_section``) and returns the device with what it brings along
(:class:`Built`): what to close, logs for the run's side folder, a count of injected faults,
the simulated truth. :mod:`labctl.rig` only picks builders and assembles their parts.

Simulated backends share a :class:`~simulators.bench.Bench` (the sample's axis, world and
renderer on the rig's clock), made by :func:`simulated_bench`. Simulator modules are
imported lazily, only when a simulated backend is built.
"""

from __future__ import annotations

import importlib.util
import json
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Generic, TextIO, TypeVar

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Camera, Frame
from drivers.stage import Stage
from labctl.clock import Clock
from labctl.errors import UserError
from labctl.lab import Lab
from labctl.protocol import Protocol

if TYPE_CHECKING:
    from simulators.bench import Bench
    from simulators.c867 import C867Emulator
    from simulators.faults import C867Faults
    from simulators.world import SampleConfig

FloatArray = NDArray[np.float64]
Truth = Callable[[Frame], FloatArray | None]
"""The simulated truth of a frame: every drum's true θ (degrees) when it was taken."""

D = TypeVar("D", Stage, Camera)


@dataclass
class Built(Generic[D]):
    """A device a backend built, and what it brings along."""

    device: D
    closers: list[Callable[[], None]] = field(default_factory=list)
    """What to close after the run, in order of creation (closed in reverse)."""
    logs: dict[str, Callable[[], str]] = field(default_factory=dict)
    """File name → text for the run's side folder (the emulator's line log)."""
    faults_injected: Callable[[], dict[str, int]] | None = None
    """Faults of the lab's ``[faults]`` struck so far, by kind."""
    truth: Truth | None = None
    """Simulated cameras: the true θ of each frame."""
    emulator_port: str | None = None
    """An emulated controller's pty path or TCP port."""


@dataclass(frozen=True)
class Context:
    """What every builder may use: the lab file, the rig's clock and, for simulated rigs,
    the bench (``None`` for the real rig) and whether the run goes through the real
    drivers (pipython over a pty, python-gphoto2 on the virtual camera)."""

    lab: Lab
    clock: Clock
    bench: Bench | None = None
    through_drivers: bool = False
    powered: bool = False
    """Simulated and emulated controllers come up as a controller that stayed powered:
    servo on and referenced (a rig rebuilt to continue an interrupted run)."""

    def require_bench(self) -> Bench:
        """The bench; a simulated backend on a rig without one is a programming error."""
        if self.bench is None:
            raise RuntimeError("a simulated backend needs the rig's simulated bench")
        return self.bench


StageBuilder = Callable[[Context], Built[Stage]]
CameraBuilder = Callable[[Context], Built[Camera]]


def require_gphoto2() -> None:
    """A one-line :class:`UserError` unless python-gphoto2 can be imported.

    The binding comes with the ``camera`` extra (it has wheels for Linux and some macOS
    builds, none for Windows), so that analysis laptops install labctl without it."""
    if importlib.util.find_spec("gphoto2") is None:
        raise UserError(
            "camera backend gphoto2 needs python-gphoto2, which is not installed: "
            "pip install 'labctl[camera]'"
        )


# -- the simulated sample ---------------------------------------------------------------


def sample_config(p: Protocol) -> SampleConfig:
    """The simulated sample of protocol ``p`` (SI units)."""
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
        law=p.model.law,
        fast_transition_deg=p.model.fast_transition_deg,
        drum_diameter_m=p.drum.diameter_um * 1e-6,
        fill_fraction=p.drum.fill_fraction,
        n_drums=p.drum.count,
        scatter_fraction=p.model.scatter_fraction,
    )


def simulated_bench(p: Protocol | None, lab: Lab, clock: Clock, seed: int) -> Bench:
    """The bench of a simulated rig: the sample of ``p`` (``None``: the default sample, 12
    drums of 2.68 µm beads) on an axis with the lab's ramp, rendered as ``[sim]`` says."""
    from simulators.bench import Bench
    from simulators.world import SampleConfig

    return Bench.build(
        sample_config(p) if p is not None else SampleConfig(),
        clock,
        seed,
        acceleration_deg_s2=lab.stage.acceleration_deg_s2,
        deceleration_deg_s2=lab.stage.deceleration_deg_s2,
        render_scale=lab.sim.render_scale,
        camera_roll_deg=lab.sim.camera_roll_deg,
    )


def _c867_faults(lab: Lab) -> C867Faults | None:
    from simulators.faults import C867Faults

    section = lab.faults.c867
    return C867Faults.from_section(section.model_dump()) if section is not None else None


# -- stages -----------------------------------------------------------------------------


def _c867(ctx: Context) -> Built[Stage]:
    from drivers.pi_c867 import C867Stage

    stage = C867Stage.from_section(ctx.lab.stage, ctx.clock)
    return Built(stage, [stage.close])


def _sim_stage(ctx: Context) -> Built[Stage]:
    from simulators.sim_stage import SimStage

    stage = SimStage.from_section(
        ctx.lab.stage, ctx.lab.sim, ctx.require_bench().axis, _c867_faults(ctx.lab)
    )
    if ctx.powered:
        stage.model.power_up(servo=True, referenced=True)
    return Built(stage, [stage.close], faults_injected=stage.faults_injected)


def _emulator_log(emulator: C867Emulator) -> str:
    return "".join(
        json.dumps({"clock_s": e.clock_s, "wall_s": e.wall_s, "dir": e.direction, "text": e.text})
        + "\n"
        for e in emulator.log()
    )


def _emulated_c867(ctx: Context) -> Built[Stage]:
    """The real C-867 driver over a pty (or TCP) to an emulator on the bench's axis."""
    from drivers.pi_c867 import C867Stage
    from simulators.c867 import C867Emulator

    emulator = C867Emulator.from_section(
        ctx.lab.sim, ctx.require_bench().axis, _c867_faults(ctx.lab)
    )
    if ctx.powered:
        emulator.controller.power_up(servo=True, referenced=True)
    try:
        if ctx.lab.stage.emulator_link == "tcp" and not ctx.through_drivers:
            tcp_port = emulator.start_tcp(0)
            port = str(tcp_port)
            stage = C867Stage.from_section(ctx.lab.stage, ctx.clock, tcp_port=tcp_port)
        else:
            port = emulator.start_pty()
            link_clock = ctx.clock if ctx.through_drivers else None
            stage = C867Stage.from_section(
                ctx.lab.stage, ctx.clock, serial_port=port, link_clock=link_clock
            )
    except BaseException:
        emulator.close()
        raise
    return Built(
        stage,
        [emulator.close, stage.close],
        logs={"c867-emulator.jsonl": lambda: _emulator_log(emulator)},
        faults_injected=emulator.faults_injected,
        emulator_port=port,
    )


STAGES: Mapping[str, StageBuilder] = {
    "c867": _c867,
    "c867-tcp": _c867,
    "sim": _sim_stage,
    "c867-emulator": _emulated_c867,
}
"""Stage backends by ``[stage] backend``."""


# -- cameras ----------------------------------------------------------------------------


def _gphoto2(ctx: Context) -> Built[Camera]:
    from drivers.nikon import NikonCamera

    require_gphoto2()
    camera = NikonCamera.from_section(ctx.lab.camera, ctx.clock)
    return Built(camera, [camera.close])


def _sim_camera(ctx: Context) -> Built[Camera]:
    from simulators.faults import CameraFaults
    from simulators.sim_camera import SimCamera

    bench = ctx.require_bench()
    section = ctx.lab.faults.camera
    faults = CameraFaults.from_section(section.model_dump() if section is not None else {})
    camera = SimCamera.from_section(ctx.lab.camera, ctx.lab.sim, bench.renderer, ctx.clock, faults)
    return Built(camera, [camera.close], faults_injected=camera.faults_injected, truth=bench.truth)


def _virtual_camera(ctx: Context) -> Built[Camera]:
    """python-gphoto2 on libgphoto2's virtual camera, fed by the bench's renderer."""
    from simulators.bench import RenderedFeed
    from simulators.vcamera import vcamera_unavailable_reason

    require_gphoto2()
    reason = vcamera_unavailable_reason()
    if reason is not None:
        raise UserError(f"--through-drivers needs libgphoto2's virtual camera: {reason}")
    tmp = tempfile.TemporaryDirectory(prefix="labctl-vcam-")
    feed = RenderedFeed(ctx.require_bench(), Path(tmp.name), ctx.lab.sim.jpeg_quality)
    camera = feed.camera(ctx.clock)
    return Built(camera, [tmp.cleanup, camera.close], truth=feed.truth)


CAMERAS: Mapping[str, CameraBuilder] = {
    "gphoto2": _gphoto2,
    "sim": _sim_camera,
    "vcamera": _virtual_camera,
}
"""Camera backends by ``[camera] backend``; ``vcamera`` is the one ``--through-drivers``
uses in place of ``sim``."""


def serve_emulator(mode: str, tcp_port: int | None, out: TextIO, clock: Clock) -> int:
    """``labctl emulate c867``: serve an emulated C-867 on ``clock`` until interrupted."""
    from simulators.c867 import run_emulator

    return run_emulator(mode, tcp_port, out, clock)
