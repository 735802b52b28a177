"""The simulated sample on its axis, as one object: kinematics, drum world, renderer, truth.

A simulated rig's stage (simulated or emulated C-867) turns :attr:`Bench.axis`; the world
reads the same axis, and the camera (simulated, or libgphoto2's virtual camera fed by
:class:`RenderedFeed`) photographs :attr:`Bench.renderer`. The true θ of a frame comes from
one place, :meth:`Bench.truth` (the world at the frame's clock time) or, for frames that
went through the virtual camera, :meth:`RenderedFeed.truth` (the world at the time the frame
was rendered). Angles are degrees, times seconds on the bench's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Frame
from drivers.nikon import NikonCamera
from labctl.clock import Clock
from simulators.kinematics import AxisKinematics
from simulators.render import RenderConfig, Renderer
from simulators.sim_camera import encode_jpeg
from simulators.vcamera import CAPTURES_PER_SESSION, VCAMERA_MODEL, VirtualCameraFeeder
from simulators.world import SampleConfig, World

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Bench:
    """A simulated sample on a rotation axis, photographed by a renderer."""

    clock: Clock
    axis: AxisKinematics
    world: World
    renderer: Renderer

    @classmethod
    def build(
        cls,
        sample: SampleConfig,
        clock: Clock,
        seed: int,
        *,
        acceleration_deg_s2: float,
        deceleration_deg_s2: float,
        render_scale: float,
        camera_roll_deg: float,
    ) -> Bench:
        """The axis at 0 deg with the given ramp, the world of ``sample`` (``seed``) on it,
        and a renderer at ``render_scale`` with the camera rolled by ``camera_roll_deg``."""
        axis = AxisKinematics(clock, 0.0, acceleration_deg_s2, deceleration_deg_s2)
        world = World(sample, axis, clock, seed)
        renderer = Renderer(world, RenderConfig(scale=render_scale, roll_deg=camera_roll_deg))
        return cls(clock, axis, world, renderer)

    def truth(self, frame: Frame) -> FloatArray:
        """The world's true θ of every drum (degrees, NaN: no pile) at the frame's time."""
        return self.world.true_theta_deg(frame.time_s)


@dataclass
class RenderedFeed:
    """The bench's frames for libgphoto2's virtual camera (JPEG at ``jpeg_quality``), and
    the truth of each frame the camera returns."""

    bench: Bench
    folder: Path
    jpeg_quality: int
    feeder: VirtualCameraFeeder = field(init=False)
    _rendered_at: dict[int, float] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        r = self.bench.renderer
        slot = max(65536, int(r.width_px * r.height_px * 1.5))
        self.feeder = VirtualCameraFeeder(self.folder, self._frame, slot_bytes=slot)

    def camera(self, clock: Clock) -> NikonCamera:
        """The gphoto2 backend on the virtual camera this feed serves (no connection yet)."""
        return NikonCamera(
            accept_models=(VCAMERA_MODEL,),
            environment=self.feeder.environment(),
            hooks=self.feeder,
            session_capture_limit=CAPTURES_PER_SESSION,
            clock=clock,
            optional_settings=frozenset({"f_number", "iso", "image_quality"}),
        )

    def _frame(self) -> bytes:
        t = self.bench.clock.now_s()
        jpeg = encode_jpeg(self.bench.renderer.render(t), self.jpeg_quality)
        self._rendered_at[self.feeder.last_seq + 1] = t
        return jpeg

    def truth(self, frame: Frame) -> FloatArray | None:
        """The true θ when ``frame`` was rendered; ``None`` for a frame not served here."""
        seq = self.feeder.identify(frame.raw)
        t = self._rendered_at.pop(seq, None) if seq is not None else None
        if t is None:
            return None
        return np.asarray(self.bench.world.true_theta_deg(t), dtype=np.float64)
