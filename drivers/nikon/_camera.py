"""The parent side of the Nikon backend: :class:`NikonCamera`, its watchdog times, retry
policy, statistics and events (what it does for a long acquisition: :mod:`drivers.nikon`).

Why this module is long (about 780 lines): :class:`NikonCamera` is one state machine —
worker, session, settings and the retry rules of one capture interlock (a retry may recycle
the session, a reconnect re-applies every setting, a watchdog kill drops the worker) — and
its methods share that state under one lock. What does not share it is elsewhere: the error
table (``_errors``), widget choices (``_choices``), the worker process (``_worker``) and its
pipe (``_ipc``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import weakref
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final, Literal, Protocol

from drivers.camera import (
    Camera,
    CameraEvent,
    CameraIdentity,
    CameraSettings,
    Frame,
    decode_image,
)
from drivers.errors import (
    CameraBusyError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraTimeoutError,
    CameraUnsupportedError,
)
from drivers.nikon._choices import (
    SETTING_FIELDS,
    SETTINGS,
    Setting,
    nearest_choice,
    same_value,
    setting_spec,
    value_of,
)
from drivers.nikon._errors import CameraWatchdogError, CameraWorkerDiedError, camera_error
from drivers.nikon._ipc import Worker, WorkerFactory, WorkerGoneError, WorkerHungError
from labctl.clock import Clock, WallClock

log = logging.getLogger("drivers.nikon")


D7100_MODEL: Final = "Nikon DSC D7100"
"""The name libgphoto2's abilities list and ``autodetect()`` give the D7100."""

# --- the parent side ---------------------------------------------------------------------


STATUS_WIDGETS = ("batterylevel", "acpower", "availableshots")
"""The status widgets :meth:`NikonCamera.status` reads by default (spec §2.3)."""


class CaptureHooks(Protocol):
    """Calls :class:`NikonCamera` makes in the parent process around the gphoto2 session.

    The virtual-camera feeder implements these to publish the frame that the next capture
    returns; a real rig needs none.
    """

    def before_session(self) -> None:
        """Called before every new ``gp.Camera`` is opened (first open, reconnect, recycle)."""
        ...

    def before_capture(self) -> None:
        """Called just before each capture request, retries included."""
        ...


@dataclass(frozen=True)
class WatchdogTimeouts:
    """Real seconds the parent waits for the worker before killing it (spec §3.4).

    A capture may take ``shutter_s + capture_margin_s`` (libgphoto2 polls the body for up to
    1000 s while it reports busy; the margin bounds that). ``open_s`` covers the worker's
    start-up and ``init()``.
    """

    open_s: float = 30.0
    config_s: float = 10.0
    capture_margin_s: float = 30.0
    close_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("open_s", "config_s", "capture_margin_s", "close_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"watchdog {name} must be > 0 s, got {getattr(self, name)}")


@dataclass(frozen=True)
class RetryPolicy:
    """How :class:`NikonCamera` retries; every wait goes through the injected clock.

    ``busy_backoff_s`` are the waits before successive retries of a busy (-110) camera; when
    they are used up the busy error is raised and the next call reconnects.
    ``reconnect_backoff_s`` are the waits between attempts to open a session (the last one
    repeats) until ``connect_timeout_s`` of clock time has passed.
    """

    busy_backoff_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 8.0)
    timeout_retries: int = 1
    corrupt_retries: int = 2
    reconnect_backoff_s: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)
    connect_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        if not self.reconnect_backoff_s or min(self.reconnect_backoff_s) <= 0:
            raise ValueError("reconnect_backoff_s needs at least one wait > 0 s")
        if any(b < 0 for b in self.busy_backoff_s):
            raise ValueError("busy_backoff_s must be >= 0 s")
        if self.timeout_retries < 0 or self.corrupt_retries < 0 or self.connect_timeout_s < 0:
            raise ValueError("retry counts and connect_timeout_s must be >= 0")


@dataclass
class NikonStats:
    """Counters for what the backend had to do; run files record them (:meth:`counters`)."""

    frames: int = 0
    capture_requests: int = 0
    workers_started: int = 0
    sessions_opened: int = 0
    open_failures: int = 0
    busy_retries: int = 0
    timeout_retries: int = 0
    error_retries: int = 0
    corrupt_retries: int = 0
    watchdog_kills: int = 0
    worker_deaths: int = 0
    disconnects: int = 0
    keep_awake_reads: int = 0


@dataclass
class _Attempts:
    busy: int = 0
    timeout: int = 0
    error: int = 0
    corrupt: int = 0
    total: int = 0
    warnings: list[str] = field(default_factory=list)


class NikonSection(Protocol):
    """The lab file's ``[camera]`` fields the Nikon backend reads (``labctl.lab.CameraSection``
    has them)."""

    @property
    def model(self) -> str: ...
    @property
    def serial(self) -> str: ...
    @property
    def session_capture_limit(self) -> int | None: ...


class NikonCamera(Camera):
    """Nikon D7100 (or libgphoto2's virtual camera) through python-gphoto2, in a worker.

    Parameters (times in seconds):

    * ``accept_models`` — camera models to use, as ``autodetect()`` names them
      (:data:`D7100_MODEL` by default; add ``"Nikon DSC D750"`` for the virtual camera).
    * ``serial`` — use only the body with this serial number.
    * ``settings`` — settings applied at every (re)connection; :meth:`configure` updates them.
    * ``optional_settings`` — :class:`CameraSettings` fields a body may lack: requesting one
      the body does not have is reported (:attr:`missing_settings`, an event, a warning) instead
      of raising :class:`CameraUnsupportedError`. Default: ``f_number`` (a microscope adapter
      without CPU contacts leaves the D7100 without an aperture setting).
    * ``environment`` — variables set in the worker before gphoto2 is imported (and again
      after: ``IOLIBS``); the feeder supplies ``VCAMERADIR``, ``XDG_CONFIG_HOME``, ``IOLIBS``.
    * ``hooks`` — :class:`CaptureHooks` called in this process before sessions and captures.
    * ``session_capture_limit`` — open a fresh ``gp.Camera`` every this many capture requests
      (``None``: never; the virtual camera needs ≤ 25).
    * ``worker_max_age_s`` — restart the worker process between captures once it is this old
      on the clock (``None``: never).
    * ``autofocus`` — the host-side ``autofocus`` setting passed with each capture (off: the
      microscope focuses, not the body).
    * ``delete_after_download`` — delete each picture from the camera after downloading it.
    * ``drain_timeout_ms`` — per-poll timeout of the event drain before each capture.
    * ``worker_factory`` — makes each worker process (:class:`Worker` by default); tests of
      the watchdog, retry and restart paths pass one whose workers misbehave on request.

    Assumptions where the spec is silent: a disconnect is raised to the caller and the next
    call reconnects (the engine decides whether to retry the frame and marks the gap);
    ``Frame.exposure_s`` and ``Frame.iso`` are the values read back from the camera, not EXIF;
    stray files announced before a capture (e.g. a NEF companion) are deleted and reported in
    the frame's warnings. One caller at a time: calls are serialised by a lock.

    The worker is started with the ``spawn`` method, which re-imports the program's main
    module in the child: a script using this class must keep its work under
    ``if __name__ == "__main__":`` (the ``labctl`` entry point and pytest do).
    """

    def __init__(
        self,
        *,
        accept_models: Sequence[str] = (D7100_MODEL,),
        serial: str | None = None,
        settings: CameraSettings | None = None,
        optional_settings: frozenset[str] = frozenset({"f_number"}),
        environment: Mapping[str, str] | None = None,
        hooks: CaptureHooks | None = None,
        session_capture_limit: int | None = None,
        clock: Clock | None = None,
        timeouts: WatchdogTimeouts | None = None,
        retry: RetryPolicy | None = None,
        worker_max_age_s: float | None = 4 * 3600.0,
        autofocus: bool = False,
        delete_after_download: bool = True,
        drain_timeout_ms: int = 10,
        worker_factory: WorkerFactory = Worker,
    ) -> None:
        if not accept_models:
            raise ValueError("accept_models must name at least one camera model")
        unknown = set(optional_settings) - set(SETTING_FIELDS)
        if unknown:
            raise ValueError(f"optional_settings: unknown fields {sorted(unknown)}")
        if session_capture_limit is not None and session_capture_limit < 1:
            raise ValueError(f"session_capture_limit must be >= 1, got {session_capture_limit}")
        if worker_max_age_s is not None and not worker_max_age_s > 0:
            raise ValueError(f"worker_max_age_s must be > 0 s, got {worker_max_age_s}")
        if drain_timeout_ms < 0:
            raise ValueError(f"drain_timeout_ms must be >= 0, got {drain_timeout_ms}")
        self.accept_models = tuple(accept_models)
        self.serial = serial
        self.optional_settings = frozenset(optional_settings)
        self.environment = dict(environment or {})
        self.hooks = hooks
        self.session_capture_limit = session_capture_limit
        self.clock: Clock = clock if clock is not None else WallClock()
        self.timeouts = timeouts if timeouts is not None else WatchdogTimeouts()
        self.retry = retry if retry is not None else RetryPolicy()
        self.worker_max_age_s = worker_max_age_s
        self.autofocus = autofocus
        self.delete_after_download = delete_after_download
        self.drain_timeout_ms = drain_timeout_ms
        self.stats = NikonStats()
        self.missing_settings: tuple[str, ...] = ()
        self._desired = settings if settings is not None else CameraSettings()
        self._readback = CameraSettings(image_quality=None, capture_target=None)
        self._worker_factory = worker_factory
        self._lock = threading.Lock()
        self._worker_slot: list[Worker] = []
        self._worker_started_s = 0.0
        self._session_open = False
        self._needs_reconnect = False
        self._session_captures = 0
        self._identity: CameraIdentity | None = None
        self._seq = 0
        self._events: deque[CameraEvent] = deque(maxlen=1000)
        # A camera dropped without close() must not leave its worker holding the USB device.
        weakref.finalize(self, _kill_workers, self._worker_slot)

    @classmethod
    def from_section(cls, section: NikonSection, clock: Clock) -> NikonCamera:
        """The camera the lab's ``[camera]`` section names (no connection yet): its model,
        its serial number (empty: any body) and its session recycling."""
        return cls(
            accept_models=(section.model,),
            serial=section.serial or None,
            clock=clock,
            session_capture_limit=section.session_capture_limit,
        )

    @property
    def _worker(self) -> Worker | None:
        return self._worker_slot[0] if self._worker_slot else None

    @_worker.setter
    def _worker(self, worker: Worker | None) -> None:
        self._worker_slot[:] = [worker] if worker is not None else []

    # public API ----------------------------------------------------------------------

    def connect(self) -> None:
        """Open the session (idempotent); retries with back-off up to ``connect_timeout_s``."""
        with self._lock:
            self._ensure_session()

    def close(self) -> None:
        """End the session and stop the worker (idempotent, never raises)."""
        with self._lock:
            worker = self._worker
            if worker is not None:
                worker.stop(self.timeouts.close_s)
            self._worker = None
            self._session_open = False
            self._needs_reconnect = False

    @property
    def connected(self) -> bool:
        """Whether a gphoto2 session is open (as far as the parent knows)."""
        return self._session_open and not self._needs_reconnect

    @property
    def worker_pid(self) -> int | None:
        """Process id of the current worker (``None`` when there is none)."""
        return self._worker.pid if self._worker is not None else None

    def identity(self) -> CameraIdentity:
        """Model, serial, firmware, lens and port of the open camera (connects if needed)."""
        with self._lock:
            self._ensure_session()
            assert self._identity is not None
            return self._identity

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply the non-``None`` fields of ``settings``; return the settings read back.

        Every value is validated against the camera's choices before anything is sent, so a
        rejected request changes nothing. The applied values are kept and re-applied after
        every reconnection. Raises :class:`CameraConfigError` (value not offered, refused,
        not read back as set) or :class:`CameraUnsupportedError` (setting absent and not in
        ``optional_settings``).
        """
        with self._lock:
            self._ensure_session()
            result = self._apply(settings)
            self._desired = _merge(self._desired, settings)
            return result

    def settings(self) -> CameraSettings:
        """The settings as the camera reports them now (``None`` where it has no such setting).

        ISO, shutter and f-number come from the raw property widgets, so a value outside the
        widget's choices is reported rather than crashing the worker.
        """
        with self._lock:
            self._ensure_session()
            self._readback = self._read_settings()
            return self._readback

    def allowed(self, field_name: str) -> tuple[str, ...]:
        """The choices the camera offers for a :class:`CameraSettings` field (empty if absent)."""
        spec = setting_spec(field_name)
        with self._lock:
            self._ensure_session()
            info = self._config_call("get_widget", name=spec.widget, with_value=False)
        return tuple(info["choices"]) if info is not None else ()

    def status(self, names: Sequence[str] = STATUS_WIDGETS) -> dict[str, str | None]:
        """Read-only status widgets as the body reports them (``None`` where it has none):
        by default ``batterylevel`` (e.g. ``"50%"``), ``acpower`` and ``availableshots``.
        Each is one widget read (never the whole tree); connects if needed."""
        with self._lock:
            self._ensure_session()
            out: dict[str, str | None] = {}
            for name in names:
                info = self._config_call("get_widget", name=name, with_value=True)
                out[name] = None if info is None else str(info.get("value"))
            return out

    def capture(self) -> Frame:
        """Take one picture, download it, delete it from the camera, check that it decodes.

        ``Frame.raw`` is the file exactly as downloaded, ``Frame.time_s`` the clock time just
        before the capture request that produced it, ``Frame.seq`` a per-instance counter.
        ``metadata`` holds ``camera_path``, ``attempts``, ``session`` (sessions opened so
        far), ``t_done_s`` (clock seconds) and ``warnings``.

        Retried inside the call: busy (``busy_backoff_s``), -10 (``timeout_retries``), -1
        (once, then once more on a fresh session), corrupt downloads (``corrupt_retries``).
        Raised: :class:`CameraStorageFullError`, :class:`CameraDisconnectedError` (also when
        the worker died) and :class:`CameraTimeoutError` (also when the watchdog fired) — after
        these the next call reconnects — and :class:`CameraError` for the rest.
        """
        with self._lock:
            self._ensure_session()
            self._maybe_restart_worker()
            attempts = _Attempts()
            while True:
                if (
                    self.session_capture_limit is not None
                    and self._session_captures >= self.session_capture_limit
                ):
                    self._recycle_session(f"{self._session_captures} captures in this session")
                frame = self._capture_once(attempts)
                if frame is not None:
                    return frame

    def keep_awake(self) -> str:
        """Read ``batterylevel`` (one widget, not the whole tree): a D7100 left idle for
        hours stops answering unless the session is kept busy (spec §2.7). Busy answers are
        retried like any configuration read; a failure propagates (the caller records it,
        and the next call reconnects if the session was lost)."""
        with self._lock:
            self._ensure_session()
            try:
                info = self._config_call("get_widget", name="batterylevel", with_value=True)
            except (CameraDisconnectedError, CameraTimeoutError):
                self._needs_reconnect = True
                raise
            self.stats.keep_awake_reads += 1
        if info is None:
            return "batterylevel not offered by this body (the read kept the session busy)"
        return f"batterylevel {info.get('value')}"

    def preview(self) -> Frame:
        """One live-view frame (``metadata['kind'] == 'preview'``); for focusing only.

        Raises :class:`CameraUnsupportedError` (-6) where the camera has no live view (the
        virtual camera). libgphoto2 leaves live view running afterwards.
        """
        with self._lock:
            self._ensure_session()
            t_trigger = self.clock.now_s()
            data = self._busy_retry(
                lambda: self._call("preview", self.timeouts.config_s, "capture")
            )
            seq = self._seq
            self._seq += 1
            return Frame(
                raw=data,
                time_s=t_trigger,
                seq=seq,
                pixels=decode_image(data),
                metadata={"kind": "preview", "backend": "gphoto2"},
            )

    def counters(self) -> dict[str, int]:
        """:attr:`stats` as a dictionary (what the run file's events record at the end)."""
        with self._lock:
            return dataclasses.asdict(self.stats)

    def pop_events(self) -> list[CameraEvent]:
        """Events since the last call (reconnects, recycles, changed settings …), oldest first."""
        with self._lock:
            events = list(self._events)
            self._events.clear()
            return events

    # worker and session ----------------------------------------------------------------

    def _event(self, kind: str, message: str) -> None:
        self._events.append(CameraEvent(self.clock.now_s(), kind, message))
        log.info("camera %s: %s", kind, message)

    def _ensure_worker(self) -> Worker:
        if self._worker is None:
            self._worker = self._worker_factory(self.environment)
            self._worker_started_s = self.clock.now_s()
            self.stats.workers_started += 1
            self._session_open = False
        return self._worker

    def _discard_worker(self) -> None:
        if self._worker is not None:
            self._worker.kill()
        self._worker = None
        self._session_open = False
        self._needs_reconnect = False

    def _call(
        self,
        op: str,
        timeout_s: float,
        context: Literal["open", "config", "capture"] = "config",
        **kwargs: Any,
    ) -> Any:
        worker = self._ensure_worker()
        try:
            reply = worker.call(op, timeout_s, kwargs)
        except WorkerHungError:
            self.stats.watchdog_kills += 1
            pid = worker.pid
            self._discard_worker()
            message = (
                f"camera {context}: '{op}' did not return within {timeout_s:g} s; "
                f"gphoto2 worker {pid} killed, the next call reconnects"
            )
            self._event("watchdog", message)
            raise CameraWatchdogError(message) from None
        except WorkerGoneError:
            self.stats.worker_deaths += 1
            description = worker.exit_description()
            self._discard_worker()
            message = (
                f"camera {context}: gphoto2 worker {worker.pid} died during '{op}' "
                f"({description}); the next call reconnects"
            )
            self._event("worker_died", message)
            raise CameraWorkerDiedError(message) from None
        if reply[0] == "ok":
            return reply[1]
        if reply[0] == "gperr":
            raise camera_error(int(reply[1]), str(reply[2]), context=context)
        raise CameraError(f"camera {context}: gphoto2 worker failed in '{op}': {reply[1]}")

    def _busy_retry(self, call: Callable[[], Any]) -> Any:
        for wait_s in (*self.retry.busy_backoff_s, None):
            try:
                return call()
            except CameraBusyError:
                if wait_s is None:
                    self._needs_reconnect = True
                    raise
                self.stats.busy_retries += 1
                self.clock.sleep_s(wait_s)
        raise AssertionError("unreachable")

    def _config_call(self, op: str, **kwargs: Any) -> Any:
        return self._busy_retry(lambda: self._call(op, self.timeouts.config_s, "config", **kwargs))

    def _ensure_session(self) -> None:
        if self._session_open and not self._needs_reconnect:
            return
        if self._session_open:
            self._close_session("reconnecting")
        deadline_s = self.clock.now_s() + self.retry.connect_timeout_s
        backoff = self.retry.reconnect_backoff_s
        failures = 0
        while True:
            try:
                self._open_session()
                if failures:
                    self._event("reconnect", f"camera session open after {failures} failures")
                return
            except (CameraDisconnectedError, CameraBusyError, CameraTimeoutError) as exc:
                self.stats.open_failures += 1
                wait_s = backoff[min(failures, len(backoff) - 1)]
                failures += 1
                if self.clock.now_s() + wait_s > deadline_s:
                    exc.add_note(
                        f"gave up after {failures} attempts in "
                        f"{self.retry.connect_timeout_s:g} s (clock time)"
                    )
                    raise
                log.warning("camera open failed (%s); retrying in %g s", exc, wait_s)
                self.clock.sleep_s(wait_s)

    def _open_session(self) -> None:
        self._ensure_worker()
        if self.hooks is not None:
            self.hooks.before_session()
        info = self._call(
            "open",
            self.timeouts.open_s,
            "open",
            models=list(self.accept_models),
            serial=self.serial,
        )
        self._session_open = True
        self._needs_reconnect = False
        self._session_captures = 0
        self.stats.sessions_opened += 1
        self._identity = CameraIdentity(
            backend="gphoto2",
            model=info["model"],
            serial=info["serial"],
            firmware=info["firmware"],
            lens=info["lens"],
            port=info["port"],
            extra={
                k: info[k] for k in ("manufacturer", "device_model", "libgphoto2", "python_gphoto2")
            },
        )
        self._event("session_opened", f"{info['model']} at {info['port']}")
        if self._config_call("get_widget", name="autofocus", with_value=False) is not None:
            self._config_call(
                "set_widget", name="autofocus", value="On" if self.autofocus else "Off"
            )
        before = self._readback
        try:
            after = self._apply(self._desired)
        except CameraError:
            # Leave no half-configured session behind: the next call opens and applies again.
            self._close_session("settings could not be applied")
            raise
        changed = [
            f"{name} {getattr(before, name)!r} -> {getattr(after, name)!r}"
            for name in SETTING_FIELDS
            if getattr(before, name) is not None and getattr(before, name) != getattr(after, name)
        ]
        if changed:
            self._event("settings_changed", "after reconnect: " + ", ".join(changed))

    def _close_session(self, reason: str) -> None:
        if self._worker is not None and self._session_open:
            try:
                self._call("close", self.timeouts.close_s)
            except CameraError as exc:
                log.warning("closing the camera session failed: %s", exc)
        self._session_open = False
        self._needs_reconnect = False
        log.info("camera session closed: %s", reason)

    def _recycle_session(self, reason: str) -> None:
        self._close_session(reason)
        self._event("session_recycled", reason)
        self._ensure_session()

    def _maybe_restart_worker(self) -> None:
        age_s = self.clock.now_s() - self._worker_started_s
        if self.worker_max_age_s is None or age_s < self.worker_max_age_s:
            return
        self._event("worker_restarted", f"worker {self.worker_pid} is {age_s:g} s old")
        if self._worker is not None:
            self._worker.stop(self.timeouts.close_s)
        self._worker = None
        self._session_open = False
        self._ensure_session()

    # settings -------------------------------------------------------------------------

    def _read_setting(self, spec: Setting) -> Any:
        info = self._config_call("get_widget", name=spec.widget, with_value=spec.raw is None)
        if info is None:
            return None
        if spec.raw is None:
            value = info.get("value")
            return str(value) if value is not None else None
        raw_info = self._config_call("get_widget", name=spec.raw, with_value=True)
        if raw_info is None or raw_info.get("value") is None:
            return None
        assert spec.from_raw is not None
        value = spec.from_raw(int(float(raw_info["value"])))
        if value is not None and spec.field == "iso":
            return int(value)
        return value

    def _read_settings(self) -> CameraSettings:
        values = {spec.field: self._read_setting(spec) for spec in SETTINGS}
        return CameraSettings(**values)

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        plan: list[tuple[Setting, str, Any, bool]] = []
        missing: list[str] = []
        for spec in SETTINGS:
            requested = getattr(settings, spec.field)
            if requested is None:
                continue
            info = self._config_call("get_widget", name=spec.widget, with_value=False)
            if info is None:
                if spec.field in self.optional_settings:
                    missing.append(spec.field)
                    continue
                raise CameraUnsupportedError(
                    f"the camera has no '{spec.widget}' setting (needed for "
                    f"{spec.field}={requested!r}); list {spec.field!r} in optional_settings "
                    "if this body may lack it"
                )
            choice = self._choose(spec, requested, info)
            plan.append((spec, choice, requested, bool(info["readonly"])))
        for spec, choice, _requested, readonly in plan:
            if readonly:
                if self._read_setting(spec) == value_of(spec, choice):
                    continue
                raise CameraConfigError(
                    f"'{spec.widget}' is read-only on this camera; set {choice!r} on the body"
                )
            self._config_call("set_widget", name=spec.widget, value=choice)
        readback = self._read_settings()
        for spec, choice, requested, _readonly in plan:
            got = getattr(readback, spec.field)
            expected = value_of(spec, choice)
            if not same_value(spec, expected, got):
                raise CameraConfigError(
                    f"{spec.field}: asked {requested!r} (choice {choice!r}), "
                    f"the camera reports {got!r}"
                )
        for name in missing:
            if name not in self.missing_settings:
                self._event("missing_setting", f"the camera has no setting for {name}")
                log.warning("camera has no setting for %s; left as it is", name)
        self.missing_settings = tuple(sorted(set(self.missing_settings) | set(missing)))
        self._readback = readback
        return readback

    def _choose(self, spec: Setting, requested: Any, info: Mapping[str, Any]) -> str:
        choices: list[str] = list(info["choices"])
        if spec.parse is None:
            if str(requested) not in choices:
                allowed = ", ".join(repr(c) for c in choices) or "none"
                raise CameraConfigError(
                    f"{spec.field} {requested!r} is not offered by the camera (allowed: {allowed})"
                )
            return str(requested)
        number = float(requested)
        if not (math.isfinite(number) and number > 0):
            raise CameraConfigError(f"{spec.field} must be a positive number, got {requested!r}")
        return nearest_choice(
            number, choices, spec.parse, what=f"{spec.field} =", shutter=spec.shutter
        )

    # capture --------------------------------------------------------------------------

    def _capture_once(self, attempts: _Attempts) -> Frame | None:
        """One capture request; a Frame, or ``None`` when the caller should try again."""
        if self.hooks is not None:
            self.hooks.before_capture()
        t_trigger = self.clock.now_s()
        timeout_s = (self._readback.shutter_s or 0.0) + self.timeouts.capture_margin_s
        self._session_captures += 1
        self.stats.capture_requests += 1
        attempts.total += 1
        try:
            reply = self._call(
                "capture",
                timeout_s,
                "capture",
                delete=self.delete_after_download,
                drain_timeout_ms=self.drain_timeout_ms,
            )
        except (CameraWatchdogError, CameraWorkerDiedError):
            raise
        except CameraBusyError:
            if attempts.busy >= len(self.retry.busy_backoff_s):
                self._needs_reconnect = True
                raise
            self.stats.busy_retries += 1
            self.clock.sleep_s(self.retry.busy_backoff_s[attempts.busy])
            attempts.busy += 1
            return None
        except CameraTimeoutError:
            if attempts.timeout >= self.retry.timeout_retries:
                self._needs_reconnect = True
                raise
            self.stats.timeout_retries += 1
            attempts.timeout += 1
            return None
        except CameraDisconnectedError as exc:
            self.stats.disconnects += 1
            self._needs_reconnect = True
            self._event("disconnect", str(exc))
            raise
        except CameraError as exc:
            if exc.code == -102:
                self._corrupt(attempts, str(exc))
                return None
            if exc.code != -1:
                raise
            attempts.error += 1
            if attempts.error > 2:
                raise
            self.stats.error_retries += 1
            attempts.warnings.append(f"capture attempt {attempts.total}: {exc}")
            if attempts.error == 2:
                self._recycle_session("two unspecified errors (-1) in a row")
            return None
        data: bytes = reply["data"]
        try:
            pixels = decode_image(data)
        except CameraError as exc:
            self._corrupt(attempts, f"{reply['path']}: {exc}")
            return None
        seq = self._seq
        self._seq += 1
        self.stats.frames += 1
        return Frame(
            raw=data,
            time_s=t_trigger,
            seq=seq,
            format="jpeg",
            pixels=pixels,
            exposure_s=self._readback.shutter_s,
            iso=self._readback.iso,
            metadata={
                "backend": "gphoto2",
                "camera_path": reply["path"],
                "attempts": attempts.total,
                "session": self.stats.sessions_opened,
                "t_done_s": self.clock.now_s(),
                "warnings": tuple(attempts.warnings + list(reply["warnings"])),
            },
        )

    def _corrupt(self, attempts: _Attempts, message: str) -> None:
        attempts.corrupt += 1
        if attempts.corrupt > self.retry.corrupt_retries:
            raise CameraError(
                f"camera capture: download still corrupt after {attempts.corrupt} attempts "
                f"({message})",
                -102,
            )
        self.stats.corrupt_retries += 1
        attempts.warnings.append(f"capture attempt {attempts.total}: corrupt download: {message}")


def _kill_workers(slot: list[Worker]) -> None:
    for worker in slot:
        worker.kill()
    slot.clear()


def _merge(base: CameraSettings, changes: CameraSettings) -> CameraSettings:
    updates = {k: v for k, v in changes.as_dict().items() if v is not None}
    return replace(base, **updates)
