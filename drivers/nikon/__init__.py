"""The Nikon D7100 backend on python-gphoto2, with the gphoto2 session in a watched process.

Everything that touches libgphoto2 runs in one **worker process** (``multiprocessing``,
spawn context) that owns the ``gp.Camera``. The parent, :class:`NikonCamera`, sends one
request at a time through a pipe and waits for the answer with a per-call watchdog
(:class:`WatchdogTimeouts`). A call that does not return in time, or a worker that dies (a
segfault in the library, an abort), costs one :class:`CameraTimeoutError` or
:class:`CameraDisconnectedError`; the worker is killed and the *next* call starts a fresh one
and reconnects. Because of this the parent never imports :mod:`gphoto2`.

What the backend does for a long acquisition (reference: the gphoto2 camera spec, §2–§3):

* **Selection** by model (``accept_models``) and optionally serial number, never by port
  (the USB address changes on every replug). The vusb virtual camera identifies itself as
  ``"Nikon DSC D750"``; it is accepted only when listed in ``accept_models``.
* **Configuration** of ISO, shutter speed, f-number, image quality and capture target. A
  requested value is matched against the widget's own choices (within 3 %, see
  :data:`CHOICE_REL_TOL`) and the *choice string* is sent, so an out-of-list value is never
  written. ISO, shutter speed and f-number are read back through the raw ``other/<hex>``
  widgets (500f, 500d, 5007): python-gphoto2 2.6.4 crashes when the named radio widget holds
  a value outside its choices, and the raw widget reads such a state safely.
* **Capture** to the camera's internal RAM (by default): drain pending events, ``capture()``,
  download with the ``CameraFile`` kept alive until the bytes are copied, delete, decode.
* **Retries** inside one call: busy (-110) with back-off through the injected clock, timeout
  (-10) once, a plain -1 once and then once more on a fresh session, a JPEG that does not
  decode (or -102) up to ``corrupt_retries`` times. Storage full, unsupported and
  configuration errors are raised at once.
* **Reconnection**: a disconnect (library code, dead or hung worker) is raised to the
  caller; the next call exits and drops the old ``gp.Camera``, creates a new one (never
  ``init()`` twice on one object: it crashes the virtual camera), retries with back-off until
  ``connect_timeout_s`` of clock time has passed, and re-applies every setting.
* **Session recycling**: ``session_capture_limit`` opens a fresh ``gp.Camera`` every *N*
  captures (the virtual camera allows 26 captures per load of its driver; ``None`` for the
  real body), and ``worker_max_age_s`` restarts the worker process now and then against slow
  leaks in the library.

Layout: this ``__init__`` is the public API; behind it ``_camera`` (:class:`NikonCamera`,
its watchdog times, retry policy, statistics and events), ``_worker`` (the code that runs in
the worker process, the only importer of gphoto2), ``_ipc`` (the parent's end of a worker and
camera detection), ``_choices`` (widget choices and raw values) and ``_errors`` (libgphoto2
codes and their exceptions). Tests that need a misbehaving worker pass a ``worker_factory``
of their own; production workers serve only the camera operations.

Times are seconds; ``Frame.time_s`` is the injected clock's time at the trigger. Waits that
belong to the retry logic go through the clock; the watchdog measures real seconds, because
the calls it watches are real library calls.
"""

from drivers.nikon._camera import (
    D7100_MODEL,
    STATUS_WIDGETS,
    CaptureHooks,
    NikonCamera,
    NikonSection,
    NikonStats,
    RetryPolicy,
    WatchdogTimeouts,
)
from drivers.nikon._choices import (
    CHOICE_REL_TOL,
    SETTING_FIELDS,
    SHUTTER_ABS_TOL_S,
    f_number_from_raw,
    iso_from_raw,
    nearest_choice,
    parse_f_number,
    parse_iso,
    parse_shutter_s,
    shutter_s_from_raw,
)
from drivers.nikon._errors import (
    GP_ERRORS,
    CameraWatchdogError,
    CameraWorkerDiedError,
    ErrorClass,
    camera_error,
    classify_gp_error,
)
from drivers.nikon._ipc import Worker, WorkerFactory, detect_cameras
from drivers.nikon._worker import WorkerError, WorkerSession

__all__ = [
    "CHOICE_REL_TOL",
    "D7100_MODEL",
    "GP_ERRORS",
    "SETTING_FIELDS",
    "SHUTTER_ABS_TOL_S",
    "STATUS_WIDGETS",
    "CameraWatchdogError",
    "CameraWorkerDiedError",
    "CaptureHooks",
    "ErrorClass",
    "NikonCamera",
    "NikonSection",
    "NikonStats",
    "RetryPolicy",
    "WatchdogTimeouts",
    "Worker",
    "WorkerError",
    "WorkerFactory",
    "WorkerSession",
    "camera_error",
    "classify_gp_error",
    "detect_cameras",
    "f_number_from_raw",
    "iso_from_raw",
    "nearest_choice",
    "parse_f_number",
    "parse_iso",
    "parse_shutter_s",
    "shutter_s_from_raw",
]
