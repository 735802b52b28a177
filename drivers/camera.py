"""The camera interface and the frame it delivers.

A :class:`Frame` keeps the bytes exactly as the camera delivered them (a JPEG for the Nikon
and for the simulated camera alike) next to the decoded pixels, the capture time on the
run's clock and what is known of the exposure. Times are seconds, exposure in seconds.
"""

from __future__ import annotations

import io
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from drivers.errors import CameraError
from drivers.identity import flat_identity


@dataclass(frozen=True)
class CameraSettings:
    """Exposure and transfer settings; ``None`` leaves a value as the camera has it.

    Strings follow libgphoto2's Nikon widget values (``image_quality="JPEG Fine"``,
    ``capture_target="Internal RAM"``).
    """

    iso: int | None = None
    shutter_s: float | None = None
    f_number: float | None = None
    image_quality: str | None = "JPEG Fine"
    capture_target: str | None = "Internal RAM"

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping for run files and JSON (``None`` values included)."""
        return {
            "iso": self.iso,
            "shutter_s": self.shutter_s,
            "f_number": self.f_number,
            "image_quality": self.image_quality,
            "capture_target": self.capture_target,
        }


@dataclass(frozen=True)
class CameraIdentity:
    """Who the camera says it is."""

    backend: str
    model: str
    serial: str = ""
    firmware: str = ""
    lens: str = ""
    port: str = ""
    extra: Mapping[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, str]:
        """Flat string mapping, for run files and JSON."""
        return flat_identity(self)


def decode_image(raw: bytes) -> NDArray[np.uint8]:
    """Decode JPEG/PNG/TIFF bytes to a greyscale (H, W) uint8 array."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(raw)) as img:
            # A colour JPEG (the D7100's) is decoded straight to its luma channel: libjpeg then
            # skips chroma decoding and colour conversion, about half the time at 6000 x 4000.
            img.draft("L", img.size)
            img.load()
            grey = img.convert("L") if img.mode != "L" else img
            return np.asarray(grey, dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as exc:  # Pillow's decode errors
        raise CameraError(f"image does not decode: {exc}") from exc


class Frame:
    """One captured frame.

    ``raw`` is the file exactly as the camera delivered it; ``pixels`` the decoded greyscale
    image (decoded lazily from ``raw`` unless given). ``time_s`` is the capture time on the
    run's clock, ``exposure_s`` the exposure time, ``stage_angle_deg`` the stage angle at
    capture when known, ``metadata`` anything else (the simulated camera puts its ground
    truth there; nothing downstream of the engine may rely on it).
    """

    __slots__ = (
        "_pixels",
        "exposure_s",
        "format",
        "iso",
        "metadata",
        "raw",
        "seq",
        "stage_angle_deg",
        "time_s",
    )

    def __init__(
        self,
        *,
        raw: bytes,
        time_s: float,
        seq: int,
        format: str = "jpeg",
        pixels: NDArray[np.uint8] | None = None,
        exposure_s: float | None = None,
        iso: int | None = None,
        stage_angle_deg: float | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.raw = raw
        self.time_s = time_s
        self.seq = seq
        self.format = format
        self._pixels = pixels
        self.exposure_s = exposure_s
        self.iso = iso
        self.stage_angle_deg = stage_angle_deg
        self.metadata: Mapping[str, Any] = metadata if metadata is not None else {}

    @property
    def pixels(self) -> NDArray[np.uint8]:
        """Decoded greyscale image, (H, W) uint8."""
        if self._pixels is None:
            self._pixels = decode_image(self.raw)
        return self._pixels

    def __repr__(self) -> str:
        return (
            f"Frame(seq={self.seq}, time_s={self.time_s:.3f}, format={self.format!r}, "
            f"{len(self.raw)} bytes)"
        )


@dataclass(frozen=True)
class CameraEvent:
    """Something a camera backend had to do that the run record should mention
    (reconnect, session recycle, restarted worker, changed setting …); ``time_s`` on the
    camera's clock."""

    time_s: float
    kind: str
    message: str


class Camera(ABC):
    """A still camera (Nikon D7100 on the microscope, or its simulation)."""

    @abstractmethod
    def connect(self) -> None:
        """Open the session (idempotent)."""

    @abstractmethod
    def close(self) -> None:
        """Close the session (idempotent, never raises for a closed camera)."""

    @abstractmethod
    def identity(self) -> CameraIdentity:
        """Model, serial, firmware and lens as the camera reports them."""

    @abstractmethod
    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply ``settings``; return the settings as read back from the camera."""

    @abstractmethod
    def capture(self) -> Frame:
        """Take one picture and return it (download and delete from the camera included)."""

    def keep_awake(self) -> str:
        """A cheap read (the battery level) that keeps an idle body from falling asleep in a
        long gap between captures; returns what was read, for the run file's events ("" by
        default: a backend without a session that sleeps reads nothing)."""
        return ""

    def pop_events(self) -> list[CameraEvent]:
        """Events since the last call, oldest first (none unless the backend has any)."""
        return []

    def counters(self) -> dict[str, int]:
        """What the backend counted so far (sessions, retries …; none by default)."""
        return {}

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
