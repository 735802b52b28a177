"""Feeds frames to libgphoto2's vusb virtual camera, so the real gphoto2 backend runs in CI.

The virtual camera (a "Nikon DSC D750" that exists only in ``vusb.so``) captures by copying
the first ``*.jpg`` of the folder ``VCAMERADIR``, and it reads that file with the size it had
when the camera was opened. The working recipe (gphoto2 camera spec §1.7) is therefore:

* the folder holds exactly one file, ``frame.jpg``, always exactly ``slot_bytes`` long: each
  JPEG is padded with zero bytes after its end-of-image marker (decoders stop there);
* before each capture the next frame is written to ``next.tmp`` and moved onto ``frame.jpg``
  with ``os.replace`` (no reader ever sees a half-written file, and no temporary name
  contains ``.jpg``);
* a fresh ``gp.Camera`` at most every :data:`CAPTURES_PER_SESSION` captures (the virtual
  camera answers "store full" to its 27th capture since its driver was loaded).

:class:`VirtualCameraFeeder` does all of this. It implements the driver's
:class:`drivers.nikon.CaptureHooks` (``before_session``, ``before_capture``), asks a
frame source (``Callable[[], bytes]`` returning a JPEG: the simulated world's renderer and
encoder, or a test's pattern) for each frame, keeps what it served by sequence number and can
tell which served frame a downloaded file is. :meth:`environment` is what the worker process
needs (``VCAMERADIR``, ``XDG_CONFIG_HOME``, ``HOME``, ``IOLIBS``).

Downloaded files equal the served *slot* (padded) bytes exactly; the JPEG itself is the slot
with its trailing zero bytes removed (:func:`strip_padding`).
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import os
import re
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Final, Literal

VCAMERA_MODEL: Final = "Nikon DSC D750"
"""The model name libgphoto2's virtual camera reports (it is hard-coded in ``vusb.c``)."""

CAPTURES_PER_SESSION: Final = 25
"""Captures per ``gp.Camera`` the virtual camera is trusted with (it fails the 27th)."""

DEFAULT_SLOT_BYTES: Final = 64 * 1024
"""Slot size for small test frames (160×120); 12 MiB suits 4000×3000 noise frames."""

FRAME_NAME: Final = "frame.jpg"
TEMP_NAME: Final = "next.tmp"

_SOI: Final = b"\xff\xd8"
_EOI: Final = b"\xff\xd9"
_MIN_LIBGPHOTO2: Final = (2, 5, 30)


class FrameTooLargeError(ValueError):
    """A JPEG does not fit the feeder's fixed slot."""


def port_driver_dir(kind: Literal["vusb", "iolibs"]) -> Path:
    """The python-gphoto2 wheel's folder of port drivers: ``vusb`` (virtual) or ``iolibs``.

    Found without importing :mod:`gphoto2` (whose import rewrites ``IOLIBS``). Raises
    :class:`FileNotFoundError` when python-gphoto2 is not installed.
    """
    spec = importlib.util.find_spec("gphoto2")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("python-gphoto2 is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / "libgphoto2" / kind


def libgphoto2_version() -> tuple[int, ...]:
    """The version of the libgphoto2 bundled with python-gphoto2, e.g. ``(2, 5, 34)``.

    Imports :mod:`gphoto2` in this process and restores the ``IOLIBS``/``CAMLIBS`` variables
    its import overwrites, so processes started later inherit the environment unchanged.
    """
    saved = {key: os.environ.get(key) for key in ("IOLIBS", "CAMLIBS")}
    try:
        import gphoto2 as gp

        text = str(gp.gp_library_version(gp.GP_VERSION_SHORT)[0])
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return tuple(int(part) for part in re.findall(r"\d+", text)[:3])


def vcamera_unavailable_reason() -> str | None:
    """Why the virtual camera cannot be used here, or ``None`` when it can.

    The guard python-gphoto2's own tests apply: the wheel's ``vusb`` port-driver folder must
    exist and libgphoto2 must be newer than 2.5.30. Tests skip (not fail) on a reason.
    """
    try:
        vusb = port_driver_dir("vusb")
    except FileNotFoundError as exc:
        return str(exc)
    if not vusb.is_dir() or not any(vusb.glob("vusb*")):
        return f"python-gphoto2 has no virtual-camera port driver ({vusb} missing)"
    version = libgphoto2_version()
    if version <= _MIN_LIBGPHOTO2:
        shown = ".".join(map(str, version))
        return f"libgphoto2 {shown} is too old for the virtual camera (need > 2.5.30)"
    return None


def check_jpeg(jpeg: bytes) -> None:
    """Raise :class:`ValueError` unless ``jpeg`` starts with SOI and ends with EOI."""
    if not (jpeg.startswith(_SOI) and jpeg.endswith(_EOI)):
        raise ValueError(
            f"frame source returned {len(jpeg)} bytes that are not a complete JPEG "
            "(must start with FF D8 and end with FF D9)"
        )


def pad_jpeg(jpeg: bytes, slot_bytes: int) -> bytes:
    """``jpeg`` followed by zero bytes up to exactly ``slot_bytes`` bytes.

    Raises :class:`FrameTooLargeError` when the JPEG is larger than the slot.
    """
    check_jpeg(jpeg)
    if len(jpeg) > slot_bytes:
        raise FrameTooLargeError(
            f"JPEG of {len(jpeg)} bytes does not fit the {slot_bytes}-byte slot of the virtual "
            "camera; create the feeder with a larger slot_bytes"
        )
    return jpeg + bytes(slot_bytes - len(jpeg))


def strip_padding(raw: bytes) -> bytes:
    """The JPEG inside a padded slot: ``raw`` without the zero bytes after its last EOI.

    A JPEG's last byte is ``0xD9``, so removing trailing zeros never cuts into it.
    """
    return raw.rstrip(b"\x00")


def blank_jpeg(width: int = 16, height: int = 16, level: int = 128) -> bytes:
    """A small uniform grey JPEG; the feeder primes the folder with it."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("L", (width, height), level).save(buffer, "JPEG", quality=90)
    return buffer.getvalue()


def _digest(jpeg: bytes) -> bytes:
    return hashlib.sha256(jpeg).digest()


class VirtualCameraFeeder:
    """Owns a ``VCAMERADIR`` and publishes the frame each virtual-camera capture returns.

    ``root`` is a directory of the feeder's own (created if missing, must otherwise be
    empty or hold only a previous feeder's folders); the camera folder is ``root/vcamera``,
    libgphoto2's host-side settings go to ``root/config`` and its legacy home to
    ``root/home``. The folder is primed with a blank frame (sequence number 0), so the camera
    can be opened before the first real frame exists; frames from ``frame_source`` get 1, 2 ….

    ``history`` bounds how many served frames are kept for :meth:`served` / :meth:`identify`
    (a 48 h run must not keep every frame in memory). Thread-safe.
    """

    def __init__(
        self,
        root: Path,
        frame_source: Callable[[], bytes],
        *,
        slot_bytes: int = DEFAULT_SLOT_BYTES,
        history: int = 256,
    ) -> None:
        if slot_bytes < 1024:
            raise ValueError(f"slot_bytes must be >= 1024, got {slot_bytes}")
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.root = Path(root)
        self.camera_dir = self.root / "vcamera"
        self.config_dir = self.root / "config"
        self.home_dir = self.root / "home"
        self.frame_source = frame_source
        self.slot_bytes = slot_bytes
        self.history = history
        self._lock = threading.Lock()
        self._served: OrderedDict[int, bytes] = OrderedDict()
        self._by_digest: dict[bytes, int] = {}
        self._next_seq = 0
        self._last_jpeg = b""
        self._undersized = 0
        self._prepare()
        self.publish(blank_jpeg())

    def _prepare(self) -> None:
        own = {self.camera_dir.name, self.config_dir.name, self.home_dir.name}
        self.root.mkdir(parents=True, exist_ok=True)
        foreign = sorted(p.name for p in self.root.iterdir() if p.name not in own)
        if foreign:
            raise ValueError(
                f"{self.root} must be empty or belong to a feeder (found {', '.join(foreign)})"
            )
        for folder in (self.camera_dir, self.config_dir, self.home_dir):
            folder.mkdir(exist_ok=True)
        self._check_camera_dir()

    def _check_camera_dir(self) -> None:
        foreign = sorted(
            p.name for p in self.camera_dir.iterdir() if p.name not in (FRAME_NAME, TEMP_NAME)
        )
        if foreign:
            raise ValueError(
                f"{self.camera_dir} must hold only {FRAME_NAME} (the virtual camera captures "
                f"the first *.jpg it finds); remove {', '.join(foreign)}"
            )

    @property
    def frame_path(self) -> Path:
        """The one file the virtual camera captures from."""
        return self.camera_dir / FRAME_NAME

    def environment(self) -> dict[str, str]:
        """Variables for the gphoto2 worker process (spec §1.1–§1.2).

        ``VCAMERADIR`` (the camera's storage), ``IOLIBS`` (the ``vusb`` port-driver folder,
        stated explicitly so it does not depend on import order), ``XDG_CONFIG_HOME`` and
        ``HOME`` (libgphoto2 persists host-side settings there; they stay in the feeder's
        folder instead of the user's).
        """
        return {
            "VCAMERADIR": str(self.camera_dir),
            "IOLIBS": str(port_driver_dir("vusb")),
            "XDG_CONFIG_HOME": str(self.config_dir),
            "HOME": str(self.home_dir),
        }

    def _write(self, data: bytes) -> None:
        temp = self.camera_dir / TEMP_NAME
        temp.write_bytes(data)
        os.replace(temp, self.frame_path)

    def publish(self, jpeg: bytes) -> int:
        """Make ``jpeg`` the frame the next capture returns; its sequence number.

        Raises :class:`FrameTooLargeError` (larger than the slot) or :class:`ValueError`
        (not a complete JPEG) before anything is written.
        """
        slot = pad_jpeg(jpeg, self.slot_bytes)
        with self._lock:
            if self._undersized > 0:
                self._undersized -= 1
                slot = jpeg
            self._write(slot)
            seq = self._next_seq
            self._next_seq += 1
            self._last_jpeg = jpeg
            self._served[seq] = jpeg
            self._by_digest[_digest(jpeg)] = seq
            while len(self._served) > self.history:
                old_seq, old_jpeg = self._served.popitem(last=False)
                if self._by_digest.get(_digest(old_jpeg)) == old_seq:
                    del self._by_digest[_digest(old_jpeg)]
            return seq

    def before_session(self) -> None:
        """Before a new ``gp.Camera``: the folder holds exactly one full-size ``frame.jpg``.

        The virtual camera fixes the file's size when it opens, so a file left short by an
        injected fault is rewritten (the last frame, padded) first.
        """
        with self._lock:
            self._check_camera_dir()
            (self.camera_dir / TEMP_NAME).unlink(missing_ok=True)
            path = self.frame_path
            if not path.is_file() or path.stat().st_size != self.slot_bytes:
                self._write(pad_jpeg(self._last_jpeg, self.slot_bytes))

    def before_capture(self) -> None:
        """Ask the frame source for the next JPEG and publish it."""
        self.publish(self.frame_source())

    def inject_undersized(self, count: int = 1) -> None:
        """Fault injection: write the next ``count`` frames without padding.

        A file shorter than the size the camera recorded makes its GetObjectInfo fail, and
        the capture answers -1 (spec §1.6); the driver's handling of that is what is tested.
        """
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        with self._lock:
            self._undersized = count

    @property
    def last_seq(self) -> int:
        """Sequence number of the most recently published frame (0: the blank primer)."""
        with self._lock:
            return self._next_seq - 1

    def served(self, seq: int) -> bytes:
        """The JPEG served as frame ``seq`` (unpadded). :class:`KeyError` if unknown/evicted."""
        with self._lock:
            try:
                return self._served[seq]
            except KeyError:
                raise KeyError(
                    f"frame {seq} was not served or fell out of the last {self.history}"
                ) from None

    def slot_image(self, seq: int) -> bytes:
        """The bytes of ``frame.jpg`` while frame ``seq`` was published (JPEG + padding)."""
        return pad_jpeg(self.served(seq), self.slot_bytes)

    def identify(self, raw: bytes) -> int | None:
        """Which served frame ``raw`` (a downloaded file, padded or not) is; ``None`` if none.

        If identical JPEGs were served more than once, the latest sequence number is given.
        """
        with self._lock:
            return self._by_digest.get(_digest(strip_padding(raw)))
