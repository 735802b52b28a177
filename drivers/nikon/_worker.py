"""The gphoto2 worker process: the only code that imports :mod:`gphoto2`, serving one
request at a time from the parent over a pipe."""

from __future__ import annotations

import gc
import logging
import os
import posixpath
import signal
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from typing import Any

from drivers.nikon._errors import GP_ERROR_BAD_PARAMETERS, GP_ERROR_MODEL_NOT_FOUND

log = logging.getLogger("drivers.nikon")

Reply = tuple[Any, ...]


class WorkerError(Exception):
    """A condition the worker reports with a libgphoto2-style code (camera not found …)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


class WorkerSession:
    """The gphoto2 session inside the worker process: thin wrappers over library calls.

    :meth:`handle` serves exactly the operations below; a worker cannot be asked to do
    anything else (tests that need a misbehaving worker pass their own session type to
    :class:`~drivers.nikon.Worker` through the camera's ``worker_factory``).
    """

    def __init__(self, gp: Any) -> None:
        self.gp = gp
        self.cam: Any = None

    def handlers(self) -> dict[str, Callable[..., Any]]:
        """The operations this session serves, by request name."""
        return {
            "autodetect": self.autodetect,
            "open": self.open,
            "close": self.close,
            "get_widget": self.get_widget,
            "set_widget": self.set_widget,
            "capture": self.capture,
            "preview": self.preview,
        }

    def handle(self, op: str, kwargs: Mapping[str, Any]) -> Any:
        handler = self.handlers().get(op)
        if handler is None:
            raise ValueError(f"unknown worker operation {op!r}")
        return handler(**kwargs)

    def _require(self) -> Any:
        if self.cam is None:
            raise WorkerError(-105, "no camera session is open")
        return self.cam

    def autodetect(self) -> list[tuple[str, str]]:
        return [(str(n), str(a)) for n, a in self.gp.Camera.autodetect().items()]

    def open(self, models: Sequence[str], serial: str | None) -> dict[str, str]:
        gp = self.gp
        self.close()
        detected = self.autodetect()
        candidates = [(name, addr) for name, addr in detected if name in models]
        if not candidates:
            found = ", ".join(f"{n!r} at {a}" for n, a in detected) or "no camera"
            raise WorkerError(
                GP_ERROR_MODEL_NOT_FOUND,
                f"no camera of model {', '.join(map(repr, models))} detected (found {found}; "
                "accept_models selects which models are used)",
            )
        ports = gp.PortInfoList()
        ports.load()
        abilities = gp.CameraAbilitiesList()
        abilities.load()
        serials: list[str] = []
        for name, addr in candidates:
            cam = gp.Camera()
            cam.set_port_info(ports[ports.lookup_path(addr)])
            cam.set_abilities(abilities[abilities.lookup_model(name)])
            cam.init()
            info = self._identity(cam, name)
            if serial is not None and info["serial"] != serial:
                serials.append(info["serial"])
                self._exit_quietly(cam)
                del cam
                gc.collect()
                continue
            self.cam = cam
            return info
        raise WorkerError(
            GP_ERROR_MODEL_NOT_FOUND,
            f"no {', '.join(map(repr, models))} with serial {serial!r} (found serials {serials})",
        )

    def _text(self, cam: Any, name: str) -> str:
        gp = self.gp
        try:
            widget = cam.get_single_config(name)
        except gp.GPhoto2Error:
            return ""
        if widget.get_type() != gp.GP_WIDGET_TEXT:
            return ""
        value = widget.get_value()
        return str(value).strip() if value else ""

    def _identity(self, cam: Any, model: str) -> dict[str, str]:
        gp = self.gp
        return {
            "model": model,
            "port": str(cam.get_port_info().get_path()),
            "serial": self._text(cam, "serialnumber"),
            "firmware": self._text(cam, "deviceversion"),
            "lens": self._text(cam, "lensname"),
            "manufacturer": self._text(cam, "manufacturer"),
            "device_model": self._text(cam, "cameramodel"),
            "libgphoto2": str(gp.gp_library_version(gp.GP_VERSION_SHORT)[0]),
            "python_gphoto2": str(gp.__version__),
        }

    def _exit_quietly(self, cam: Any) -> None:
        try:
            cam.exit()
        except self.gp.GPhoto2Error as exc:
            log.debug("exit of the old camera session failed: %s", exc)

    def close(self) -> None:
        if self.cam is not None:
            self._exit_quietly(self.cam)
            self.cam = None
            gc.collect()

    def get_widget(self, name: str, with_value: bool) -> dict[str, Any] | None:
        gp = self.gp
        cam = self._require()
        try:
            widget = cam.get_single_config(name)
        except gp.GPhoto2Error as exc:
            if exc.code == GP_ERROR_BAD_PARAMETERS:
                return None
            raise
        kind = widget.get_type()
        info: dict[str, Any] = {
            "readonly": bool(widget.get_readonly()),
            "choices": [],
            "kind": int(kind),
        }
        if kind in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU):
            info["choices"] = [str(c) for c in widget.get_choices()]
        if with_value:
            info["value"] = widget.get_value()
        return info

    def set_widget(self, name: str, value: str) -> None:
        cam = self._require()
        widget = cam.get_single_config(name)
        widget.set_value(value)
        cam.set_single_config(name, widget)

    def _drain(self, cam: Any, timeout_ms: int, limit: int = 100) -> list[str]:
        """Read pending events until none is left; delete stray files (companions …)."""
        gp = self.gp
        strays: list[str] = []
        for _ in range(limit):
            kind, data = cam.wait_for_event(timeout_ms)
            if kind == gp.GP_EVENT_TIMEOUT:
                break
            if kind == gp.GP_EVENT_FILE_ADDED:
                strays.append(posixpath.join(data.folder, data.name))
                try:
                    cam.file_delete(data.folder, data.name)
                except gp.GPhoto2Error as exc:
                    strays.append(f"(not deleted: {exc})")
        return strays

    def capture(self, delete: bool, drain_timeout_ms: int) -> dict[str, Any]:
        gp = self.gp
        cam = self._require()
        strays = self._drain(cam, drain_timeout_ms)
        path = cam.capture(gp.GP_CAPTURE_IMAGE)
        camera_file = cam.file_get(path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
        # The memoryview does not keep the CameraFile alive: copy before dropping it.
        data = bytes(memoryview(camera_file.get_data_and_size()))
        del camera_file
        warnings = [f"stray file from an earlier capture: {s}" for s in strays]
        if delete:
            try:
                cam.file_delete(path.folder, path.name)
            except gp.GPhoto2Error as exc:
                warnings.append(f"could not delete {path.folder}/{path.name}: {exc}")
        return {"data": data, "path": posixpath.join(path.folder, path.name), "warnings": warnings}

    def preview(self) -> bytes:
        cam = self._require()
        camera_file = cam.capture_preview()
        data = bytes(memoryview(camera_file.get_data_and_size()))
        del camera_file
        return data


def worker_main(
    conn: Connection, environment: dict[str, str], session_type: type[WorkerSession]
) -> None:
    """Entry point of the worker process: apply the environment, import gphoto2, serve the
    requests with a ``session_type`` session (:class:`WorkerSession` in production)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    os.environ.update(environment)
    import gphoto2 as gp

    # gphoto2/__init__ rewrites IOLIBS from VCAMERADIR; an explicit choice wins.
    os.environ.update(environment)
    session = session_type(gp)
    try:
        while True:
            try:
                op, kwargs = conn.recv()
            except (EOFError, OSError):
                break
            if op == "quit":
                session.close()
                conn.send(("ok", None))
                break
            reply: Reply
            try:
                reply = ("ok", session.handle(op, kwargs))
            except gp.GPhoto2Error as exc:
                reply = ("gperr", int(exc.code), str(exc.string))
            except WorkerError as exc:
                reply = ("gperr", exc.code, str(exc))
            except Exception as exc:
                reply = ("exc", f"{type(exc).__name__}: {exc}")
            conn.send(reply)
    finally:
        session.close()
        conn.close()
