"""The simulated Nikon D7100: renders the drum world at capture time and hands back a JPEG.

API summary::

    SimCamera(renderer, clock=None, *, jpeg_quality=95, capture_cycle_s=1.5, faults=None,
              serial="SIM-D7100-0001", settings=CameraSettings(iso=200, shutter_s=1/125),
              auto_off_s=None)
    cam.connect() / cam.close() / cam.identity() / cam.configure(settings) / cam.capture()
    cam.trigger() / cam.fetch()    the two halves of a capture (the body's cycle between)
    cam.keep_awake()               a cheap read (battery level) that resets the idle timer
    cam.settings                   the settings as the camera holds them
    cam.attempts                   capture attempts so far (failed ones included)
    encode_jpeg(pixels, quality)   greyscale JPEG bytes (also a frame source for vcamera)
    D7100_ISO_CHOICES, D7100_SHUTTER_CHOICES_S

The camera behaves like the D7100 body: a capture is a trigger, which takes the picture
at the clock's current time ``t`` (the frame's ``time_s``), and a fetch of the image, which
is in host memory ``capture_cycle_s`` after the trigger (exposure, write to SDRAM and USB
download of the JPEG; ../shared/specs/gphoto2-camera.md §2.5–2.6). A trigger while the
previous image was not fetched is refused busy (−110), as the body does (§2.5 c). The
world is rendered at ``t`` with the current exposure (brightness ∝ shutter × ISO / f²;
the camera sits on a microscope port without a lens, so ``f_number`` stays ``None``
unless set) and encoded as a greyscale JPEG with Pillow. The frame's ``time_s`` is the
moment the world was rendered, so the world's truth of a frame is
``world.true_theta_deg(frame.time_s)`` (:meth:`simulators.bench.Bench.truth`, the one route
of the truth into run files); the metadata carries the phases, the camera roll and the
render scale. With ``auto_off_s``, a body left idle (no capture, configure or
:meth:`~SimCamera.keep_awake` read) that long falls asleep and stops answering (−52) until
the session is opened again (§2.7).

Faults come from :class:`simulators.faults.CameraFaults` and raise the
:mod:`drivers.errors` classes with libgphoto2's codes.
"""

from __future__ import annotations

import io
import math
import threading
from dataclasses import replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from drivers.camera import Camera, CameraIdentity, CameraSettings, Frame
from drivers.errors import CameraBusyError, CameraConfigError, CameraDisconnectedError, CameraError
from labctl.clock import Clock
from simulators.faults import (
    GP_ERROR,
    GP_ERROR_BAD_PARAMETERS,
    GP_ERROR_CAMERA_BUSY,
    GP_ERROR_IO_USB_FIND,
    GP_ERROR_MODEL_NOT_FOUND,
    CameraFaults,
    EventCounter,
    camera_fault_error,
)
from simulators.render import Renderer

D7100_ISO_CHOICES: tuple[int, ...] = (
    100, 125, 160, 200, 250, 320, 400, 500, 640, 800, 1000, 1250, 1600, 2000, 2500, 3200,
    4000, 5000, 6400,
)  # fmt: skip
"""ISO values the D7100 offers in 1/3-stop steps (Hi modes not simulated)."""

D7100_SHUTTER_CHOICES_S: tuple[float, ...] = tuple(
    [30, 25, 20, 15, 13, 10, 8, 6, 5, 4, 3, 2.5, 2, 1.6, 1.3, 1, 0.8, 0.6, 0.5, 0.4, 0.3]
    + [
        1.0 / d
        for d in (
            4, 5, 6, 8, 10, 13, 15, 20, 25, 30, 40, 50, 60, 80, 100, 125, 160, 200, 250, 320,
            400, 500, 640, 800, 1000, 1250, 1600, 2000, 2500, 3200, 4000, 5000, 6400, 8000,
        )
    ]
)  # fmt: skip
"""Shutter speeds of the D7100 in 1/3-stop steps, seconds (bulb not simulated)."""

JPEG_QUALITIES = ("JPEG Fine", "JPEG Normal", "JPEG Basic")
CAPTURE_TARGETS = ("Internal RAM", "Memory card")


def encode_jpeg(pixels: NDArray[np.uint8], quality: int = 95) -> bytes:
    """Encode a greyscale (H, W) uint8 image as baseline JPEG bytes (Pillow)."""
    if pixels.ndim != 2 or pixels.dtype != np.uint8:
        raise ValueError(f"expected a (H, W) uint8 image, got {pixels.shape} {pixels.dtype}")
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _matching_shutter(shutter_s: float) -> float | None:
    for choice in D7100_SHUTTER_CHOICES_S:
        if math.isclose(choice, shutter_s, rel_tol=0.02):
            return choice
    return None


class SimCameraSection(Protocol):
    """The lab file's ``[sim]`` fields the simulated camera reads."""

    @property
    def jpeg_quality(self) -> int: ...


class CameraBodySection(Protocol):
    """The lab file's ``[camera]`` fields the simulated camera reads."""

    @property
    def capture_cycle_s(self) -> float: ...


class SimCamera(Camera):
    """A simulated D7100 on the microscope, rendering ``renderer``'s world.

    ``clock`` defaults to the world's clock. Thread-safe: captures are serialised; ``close``
    never waits for a capture in progress.
    """

    def __init__(
        self,
        renderer: Renderer,
        clock: Clock | None = None,
        *,
        jpeg_quality: int = 95,
        capture_cycle_s: float = 1.5,
        faults: CameraFaults | None = None,
        serial: str = "SIM-D7100-0001",
        settings: CameraSettings | None = None,
        auto_off_s: float | None = None,
    ) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        if capture_cycle_s < 0:
            raise ValueError(f"capture_cycle_s must be >= 0, got {capture_cycle_s}")
        if auto_off_s is not None and auto_off_s <= 0:
            raise ValueError(f"auto_off_s must be > 0, got {auto_off_s}")
        self.renderer = renderer
        self.clock = clock if clock is not None else renderer.world.clock
        self.jpeg_quality = jpeg_quality
        self.capture_cycle_s = capture_cycle_s
        """Trigger to image in host memory, s on the clock."""
        self.auto_off_s = auto_off_s
        """Idle time after which the body falls asleep, s (None: never)."""
        self.faults = faults if faults is not None else CameraFaults()
        self.serial = serial
        self.counter = EventCounter()
        self._settings = CameraSettings(iso=200, shutter_s=1.0 / 125.0, f_number=None)
        if settings is not None:
            self._settings = self._validated(settings)
        self._lock = threading.RLock()
        self._connected = False
        self._away_until_s = -math.inf
        self._seq = 0
        self._pending: tuple[Frame, float] | None = None
        """The triggered image not fetched yet, and when it is in host memory (clock s)."""
        self._last_active_s = self.clock.now_s()

    @classmethod
    def from_section(
        cls,
        camera: CameraBodySection,
        sim: SimCameraSection,
        renderer: Renderer,
        clock: Clock,
        faults: CameraFaults,
    ) -> SimCamera:
        """The simulated camera the lab describes, photographing ``renderer``: ``[camera]``
        ``capture_cycle_s``, ``[sim]`` ``jpeg_quality``, the lab's camera ``faults``."""
        return cls(
            renderer,
            clock,
            jpeg_quality=sim.jpeg_quality,
            capture_cycle_s=camera.capture_cycle_s,
            faults=faults,
        )

    # ---------------------------------------------------------------- session

    def connect(self) -> None:
        """Open the session (idempotent); fails with −105 while the camera is away."""
        if self._connected:
            return
        n = self.counter.next("connect")
        if self.faults.connect_fail.hits(n):
            raise CameraDisconnectedError(
                f"no camera found (simulated fault on connect attempt {n})",
                GP_ERROR_MODEL_NOT_FOUND,
            )
        if self.clock.now_s() < self._away_until_s:
            raise CameraDisconnectedError(
                "no camera found (simulated disconnect still in progress)",
                GP_ERROR_MODEL_NOT_FOUND,
            )
        self._connected = True
        self._pending = None
        self._last_active_s = self.clock.now_s()

    def close(self) -> None:
        """Close the session (idempotent, never raises)."""
        self._connected = False

    @property
    def connected(self) -> bool:
        """True while a session is open."""
        return self._connected

    @property
    def attempts(self) -> int:
        """Capture attempts so far, failed ones included."""
        return self.counter.count("capture")

    @property
    def frames_served(self) -> int:
        """Frames delivered so far (captures that returned a frame; seq 0 … this − 1)."""
        return self._seq

    def faults_injected(self) -> dict[str, int]:
        """Faults of :attr:`faults` struck so far, by ``"camera <kind>"``."""
        out: dict[str, int] = {}
        for n in range(1, self.attempts + 1):
            kind = self.faults.capture_fault(n)
            if kind is not None:
                out[f"camera {kind}"] = out.get(f"camera {kind}", 0) + 1
        struck = sum(
            self.faults.connect_fail.hits(n) for n in range(1, self.counter.count("connect") + 1)
        )
        if struck:
            out["camera connect_fail"] = struck
        return out

    def identity(self) -> CameraIdentity:
        """Backend ``sim``, model ``Simulated D7100``, with the render scale as extra."""
        return CameraIdentity(
            backend="sim",
            model="Simulated D7100",
            serial=self.serial,
            firmware="labctl-sim",
            lens="10x/0.25 objective (simulated)",
            port="sim:",
            extra={
                "render_scale": f"{self.renderer.config.scale:g}",
                "um_per_px": f"{self.renderer.um_per_px:.6g}",
                "roll_deg": f"{self.renderer.roll_deg:g}",
                "seed": str(self.renderer.seed),
            },
        )

    # ---------------------------------------------------------------- settings

    @property
    def settings(self) -> CameraSettings:
        """The settings as the camera holds them."""
        return self._settings

    def _validated(self, settings: CameraSettings) -> CameraSettings:
        cur = self._settings
        iso, shutter, fno = cur.iso, cur.shutter_s, cur.f_number
        quality, target = cur.image_quality, cur.capture_target
        if settings.iso is not None:
            if settings.iso not in D7100_ISO_CHOICES:
                raise CameraConfigError(
                    f"ISO {settings.iso} is not offered (choices {D7100_ISO_CHOICES})",
                    GP_ERROR_BAD_PARAMETERS,
                )
            iso = settings.iso
        if settings.shutter_s is not None:
            match = _matching_shutter(settings.shutter_s)
            if match is None:
                raise CameraConfigError(
                    f"shutter {settings.shutter_s} s is not a D7100 speed (30 s … 1/8000 s "
                    "in 1/3 stops)",
                    GP_ERROR_BAD_PARAMETERS,
                )
            shutter = match
        if settings.f_number is not None:
            if not 1.0 <= settings.f_number <= 32.0:
                raise CameraConfigError(
                    f"f-number {settings.f_number} outside 1 … 32", GP_ERROR_BAD_PARAMETERS
                )
            fno = settings.f_number
        if settings.image_quality is not None:
            if settings.image_quality not in JPEG_QUALITIES:
                raise CameraConfigError(
                    f"image quality {settings.image_quality!r} not simulated "
                    f"(choices {JPEG_QUALITIES})",
                    GP_ERROR_BAD_PARAMETERS,
                )
            quality = settings.image_quality
        if settings.capture_target is not None:
            if settings.capture_target not in CAPTURE_TARGETS:
                raise CameraConfigError(
                    f"capture target {settings.capture_target!r} unknown "
                    f"(choices {CAPTURE_TARGETS})",
                    GP_ERROR_BAD_PARAMETERS,
                )
            target = settings.capture_target
        return replace(
            cur,
            iso=iso,
            shutter_s=shutter,
            f_number=fno,
            image_quality=quality,
            capture_target=target,
        )

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply ``settings`` (``None`` fields unchanged); return them as read back.

        Values must be ones the D7100 offers (a shutter time within 2 % of a 1/3-stop speed
        is read back as that speed); anything else is a :class:`CameraConfigError` (−2).
        """
        self._require_connected()
        n = self.counter.next("configure")
        if self.faults.config_reject.hits(n):
            raise CameraConfigError(
                f"camera refused the settings (simulated fault on configure call {n})", GP_ERROR
            )
        self._settings = self._validated(settings)
        return self._settings

    def _require_connected(self) -> None:
        """Raise unless the session is open and the body awake; the body is active now."""
        if not self._connected:
            raise CameraDisconnectedError("camera is not connected", GP_ERROR_IO_USB_FIND)
        now = self.clock.now_s()
        idle_s = now - self._last_active_s
        if self.auto_off_s is not None and idle_s > self.auto_off_s:
            self._connected = False
            self.counter.next("asleep")
            raise CameraDisconnectedError(
                f"camera does not answer: asleep after {idle_s:.0f} s idle (auto-off "
                f"{self.auto_off_s:g} s)",
                GP_ERROR_IO_USB_FIND,
            )
        self._last_active_s = now

    def keep_awake(self) -> str:
        """Read the battery level, a cheap read that keeps the body from falling asleep."""
        with self._lock:
            self._require_connected()
            self.counter.next("keep_awake")
            return "batterylevel 100%"

    # ---------------------------------------------------------------- capture

    def capture(self) -> Frame:
        """Take one picture of the world now and return it once fetched (a capture cycle
        later on the clock); see the module docstring."""
        with self._lock:
            self.trigger()
            return self.fetch()

    def fetch(self) -> Frame:
        """Wait on the clock until the triggered image is in host memory and return it."""
        with self._lock:
            if self._pending is None:
                raise CameraError("no image to fetch: nothing was triggered", GP_ERROR)
            frame, ready_s = self._pending
            self.clock.sleep_s(ready_s - self.clock.now_s())
            self._pending = None
            self._last_active_s = self.clock.now_s()
            return frame

    def trigger(self) -> None:
        """Take the picture now; its image can be fetched a capture cycle later.

        Raises :class:`CameraBusyError` (−110) while the previous image was not fetched.
        """
        with self._lock:
            self._require_connected()
            if self._pending is not None:
                raise CameraBusyError(
                    "camera busy: I/O in progress (the previous image was not fetched)",
                    GP_ERROR_CAMERA_BUSY,
                )
            n = self.counter.next("capture")
            fault = self.faults.capture_fault(n)
            if fault is not None:
                self._fail(fault, n)
            s = self._settings
            t_s = self.clock.now_s()
            pixels = self.renderer.render(
                t_s, shutter_s=s.shutter_s, iso=s.iso, f_number=s.f_number, seq=self._seq
            )
            quality = {"JPEG Fine": self.jpeg_quality, "JPEG Normal": 75, "JPEG Basic": 50}
            raw = encode_jpeg(pixels, quality.get(s.image_quality or "", self.jpeg_quality))
            ws = self.renderer.world.state(t_s)
            metadata: dict[str, Any] = {
                "phase": ws.phase,
                "roll_deg": self.renderer.roll_deg,
                "render_scale": self.renderer.config.scale,
                "attempt": n,
            }
            frame = Frame(
                raw=raw,
                time_s=t_s,
                seq=self._seq,
                format="jpeg",
                pixels=None,  # decoded lazily by whoever needs the pixels (off this thread)
                exposure_s=s.shutter_s,
                iso=s.iso,
                stage_angle_deg=ws.stage_angle_deg,
                metadata=metadata,
            )
            self._seq += 1
            self._pending = (frame, t_s + self.capture_cycle_s)

    def _fail(self, fault: str, n: int) -> None:
        f = self.faults
        if fault == "hang":
            self.clock.sleep_s(f.hang_s)
        elif fault == "timeout":
            self.clock.sleep_s(f.timeout_s)
        elif fault == "disconnect":
            self._connected = False
            self._away_until_s = self.clock.now_s() + f.disconnect_s
        raise camera_fault_error(fault, n, f.error_code)
