"""libgphoto2 result codes: their class and the :mod:`drivers.errors` exception for each
(reference: the gphoto2 camera spec, §3.2)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal

from drivers.errors import (
    CameraBusyError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraStorageFullError,
    CameraTimeoutError,
    CameraUnsupportedError,
)

GP_ERROR_BAD_PARAMETERS: Final = -2
GP_ERROR_MODEL_NOT_FOUND: Final = -105

ErrorClass = Literal[
    "transient",
    "reconnect",
    "disconnect",
    "environment",
    "ambiguous",
    "storage",
    "operation",
    "programming",
    "unsupported",
    "cancelled",
    "fatal",
    "corrupt",
    "unknown",
]

GP_ERRORS: Final[Mapping[int, tuple[str, ErrorClass]]] = {
    -110: ("GP_ERROR_CAMERA_BUSY", "transient"),
    -10: ("GP_ERROR_TIMEOUT", "transient"),
    -7: ("GP_ERROR_IO", "reconnect"),
    -34: ("GP_ERROR_IO_READ", "reconnect"),
    -35: ("GP_ERROR_IO_WRITE", "reconnect"),
    -37: ("GP_ERROR_IO_UPDATE", "reconnect"),
    -51: ("GP_ERROR_IO_USB_CLEAR_HALT", "reconnect"),
    -52: ("GP_ERROR_IO_USB_FIND", "disconnect"),
    -105: ("GP_ERROR_MODEL_NOT_FOUND", "disconnect"),
    -53: ("GP_ERROR_IO_USB_CLAIM", "environment"),
    -60: ("GP_ERROR_IO_LOCK", "environment"),
    -1: ("GP_ERROR", "ambiguous"),
    -3: ("GP_ERROR_NO_MEMORY", "storage"),
    -115: ("GP_ERROR_NO_SPACE", "storage"),
    -113: ("GP_ERROR_CAMERA_ERROR", "operation"),
    -108: ("GP_ERROR_FILE_NOT_FOUND", "operation"),
    -107: ("GP_ERROR_DIRECTORY_NOT_FOUND", "operation"),
    -2: ("GP_ERROR_BAD_PARAMETERS", "programming"),
    -6: ("GP_ERROR_NOT_SUPPORTED", "unsupported"),
    -112: ("GP_ERROR_CANCEL", "cancelled"),
    -4: ("GP_ERROR_LIBRARY", "fatal"),
    -5: ("GP_ERROR_UNKNOWN_PORT", "fatal"),
    -31: ("GP_ERROR_IO_INIT", "fatal"),
    -102: ("GP_ERROR_CORRUPTED_DATA", "corrupt"),
}
"""libgphoto2 result codes a long acquisition must handle, with their class (spec §3.2)."""

_HINTS: Final[Mapping[ErrorClass, str]] = {
    "environment": (
        "another program holds the camera: on desktop Linux usually gvfs (run "
        "'gio mount -s gphoto2' and stop gvfs-gphoto2-volume-monitor), or another gphoto2 "
        "user (Darktable, Entangle, a stray script)"
    ),
    "fatal": (
        "libgphoto2 could not load its drivers: the python-gphoto2 installation or the "
        "IOLIBS/CAMLIBS environment is broken"
    ),
    "storage": "the camera's storage is full: capture to 'Internal RAM' or empty the card",
}


def classify_gp_error(code: int) -> ErrorClass:
    """The class of a libgphoto2 result code (``"unknown"`` for codes not in the table)."""
    entry = GP_ERRORS.get(code)
    return entry[1] if entry is not None else "unknown"


def camera_error(
    code: int, message: str, *, context: Literal["open", "config", "capture"] = "capture"
) -> CameraError:
    """The :mod:`drivers.errors` exception for a libgphoto2 result ``code`` (spec §3.2).

    -110 → busy; -10 → timeout; -7, -34, -35, -37, -51, -52, -105 → disconnected (reconnect);
    -53, -60 → disconnected with a hint (another program holds the camera; retried slowly);
    -3, -115 → storage full; -2 → configuration error; -1 → configuration error during
    configuration (the camera refused the value), else a plain :class:`CameraError`; -6 →
    unsupported; everything else (-113, -107, -108, -112, -4, -5, -31, -102, unknown codes) →
    :class:`CameraError`. The exception's ``code`` is always ``code``.
    """
    name = GP_ERRORS.get(code, (f"GP_ERROR {code}", "unknown"))[0]
    kind = classify_gp_error(code)
    text = f"camera {context}: {message} (libgphoto2 {code} {name})"
    hint = _HINTS.get(kind)
    if hint is not None:
        text = f"{text}; {hint}"
    if code == -110:
        return CameraBusyError(text, code)
    if code == -10:
        return CameraTimeoutError(text, code)
    if kind in ("reconnect", "disconnect", "environment"):
        return CameraDisconnectedError(text, code)
    if kind == "storage":
        return CameraStorageFullError(text, code)
    if code == -2 or (code == -1 and context == "config"):
        return CameraConfigError(text, code)
    if code == -6:
        return CameraUnsupportedError(text, code)
    return CameraError(text, code)


class CameraWatchdogError(CameraTimeoutError):
    """A gphoto2 call did not return within its watchdog time; the worker was killed."""


class CameraWorkerDiedError(CameraDisconnectedError):
    """The gphoto2 worker process died during a call (a crash inside the library)."""
