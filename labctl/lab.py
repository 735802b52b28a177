"""Lab files: which hardware a run uses, and how to reach it.

A lab file (TOML, validated strictly like protocols) names the backend of each device and
its settings: the stage's serial port, baud rate, soft limits and speeds; the camera's
model and serial. Three lab files ship inside the package and are selected by name:

* ``rig`` — the real rig: PI C-867 on ``/dev/ttyUSB0`` at 115200 baud, Nikon D7100 on USB;
* ``sim`` — the simulated rig (drum world, simulated stage and camera);
* ``sim-c867`` — the simulated sample and camera with the real C-867 driver talking GCS to
  an emulated controller that the run starts itself (stage backend ``c867-emulator``), on
  the run's scaled clock (``--time-scale``).

A lab with simulated devices may carry a ``[faults]`` section, validated like the rest:
``[faults.camera]`` schedules faults of the simulated camera over its capture attempts,
``[faults.c867]`` strikes the C-867's wire and axis at chosen occurrences of the commands it
receives (the emulated controller's, or the simulated stage's in-process one).
``--lab NAME`` picks a shipped file, ``--lab PATH`` the lab's own.
Nothing here imports :mod:`simulators`; :mod:`labctl.rig` turns these sections into
simulator objects.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from drivers.stage import M660_MAX_SPEED_DEG_S, StageLimits
from labctl.errors import InvalidFileError, Problem, UserError
from labctl.protocol import pydantic_problems, read_toml

SHIPPED = ("rig", "sim", "sim-c867")

D7100_CAPTURE_CYCLE_S = 1.5
"""The D7100's capture cycle for a JPEG Fine still to SDRAM, downloaded over USB 2.0, s:
public reports give 1–2 s (../shared/specs/gphoto2-camera.md §2.6: gphoto2#8 "around 2
seconds", python-gphoto2#63 1.1 s on a D5600, libgphoto2#309 1.0 s + 0.16 s read);
re-measure on the rig."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class LabInfo(_Section):
    """Who and where."""

    name: str = Field(min_length=1)
    description: str = ""


class StageSection(_Section):
    """The rotation stage: backend, link and what it may be asked to do."""

    backend: Literal["c867", "c867-tcp", "c867-emulator", "sim"]
    port: str = Field(default="/dev/ttyUSB0", description="serial device (c867)")
    emulator_link: Literal["pty", "tcp"] = Field(
        default="pty",
        description="c867-emulator: serve the emulated controller on a pty (like the USB "
        "serial port) or on a localhost TCP port (a dropped link can then be reconnected)",
    )
    baud: Literal[9600, 19200, 38400, 115200] = 115200
    host: str = Field(default="127.0.0.1", description="emulator host (c867-tcp)")
    tcp_port: int = Field(default=50000, ge=1, le=65535)
    reply_timeout_s: float = Field(default=2.0, gt=0, le=60)
    min_deg: float = Field(default=-7200.0, allow_inf_nan=False)
    max_deg: float = Field(default=7200.0, allow_inf_nan=False)
    max_speed_deg_s: float = Field(default=M660_MAX_SPEED_DEG_S, gt=0, le=M660_MAX_SPEED_DEG_S)
    default_speed_deg_s: float = Field(default=90.0, gt=0, le=M660_MAX_SPEED_DEG_S)
    acceleration_deg_s2: float = Field(default=5000.0, gt=0, allow_inf_nan=False)
    deceleration_deg_s2: float = Field(default=5000.0, gt=0, allow_inf_nan=False)
    force_reference: bool = Field(default=False, description="run FRF even if referenced")

    def limits(self) -> StageLimits:
        """The soft limits and speeds as a :class:`StageLimits`."""
        return StageLimits(
            min_deg=self.min_deg,
            max_deg=self.max_deg,
            max_speed_deg_s=self.max_speed_deg_s,
            default_speed_deg_s=self.default_speed_deg_s,
            acceleration_deg_s2=self.acceleration_deg_s2,
            deceleration_deg_s2=self.deceleration_deg_s2,
        )


class CameraSection(_Section):
    """The camera: backend and which body."""

    backend: Literal["gphoto2", "sim"]
    model: str = "Nikon DSC D7100"
    serial: str = Field(default="", description="select this body when several are connected")
    capture_timeout_s: float = Field(default=30.0, gt=0, le=1000)
    session_capture_limit: int | None = Field(
        default=None, ge=1, description="recycle the gphoto2 session every N captures"
    )
    capture_cycle_s: float = Field(
        default=D7100_CAPTURE_CYCLE_S,
        gt=0,
        le=60,
        allow_inf_nan=False,
        description="the body's capture cycle, s: trigger to image downloaded; the camera "
        "is busy that long (D7100, JPEG Fine to SDRAM over USB 2.0: about 1.5 s)",
    )
    keep_awake_s: float = Field(
        default=60.0,
        gt=0,
        le=3600,
        allow_inf_nan=False,
        description="during a longer gap between captures the session is kept awake by a "
        "cheap read (the battery level) every this many seconds",
    )


class SimSection(_Section):
    """The simulated world and camera (used when a backend is ``sim``)."""

    render_scale: float = Field(
        default=1 / 3, gt=0, le=1, description="1 = 6000 × 4000; 1/3 = 2000 × 1333"
    )
    camera_roll_deg: float = Field(default=0.3, ge=-10, le=10, allow_inf_nan=False)
    jpeg_quality: int = Field(default=92, ge=50, le=100)
    reference_duration_s: float = Field(default=2.0, ge=0, le=120)


class MonitorSection(_Section):
    """What a run publishes for viewers (``labctl serve``) beside its journal."""

    heartbeat_s: float = Field(
        default=30.0,
        ge=1,
        le=30,
        allow_inf_nan=False,
        description="real seconds between two heartbeats of the progress file (at most 30)",
    )


NoticeEvent = Literal["completed", "failed", "aborted", "interrupted", "stalled", "disk_low"]
NOTICE_EVENTS: tuple[NoticeEvent, ...] = (
    "completed", "failed", "aborted", "interrupted", "stalled", "disk_low",
)  # fmt: skip


def _argv(value: object) -> object:
    import shlex

    return shlex.split(value) if isinstance(value, str) else value


class NotifySection(_Section):
    """Who is told when a run ends, stalls or its disk runs low (see :mod:`labctl.notify`)."""

    command: Annotated[list[str], BeforeValidator(_argv)] = Field(
        default=[],
        description="program and arguments (a list, or a string split like a shell would, "
        "never run by a shell); the notice is in its LABCTL_* environment",
    )
    apprise: list[str] = Field(default=[], description="apprise URLs (mail, chat...)")
    events: list[NoticeEvent] = Field(default=list(NOTICE_EVENTS))
    disk_low_bytes: int = Field(
        default=5_000_000_000, ge=0, description="free space of the output folder, bytes"
    )
    timeout_s: float = Field(default=30.0, gt=0, le=600, allow_inf_nan=False)


Occurrence = Annotated[int, Field(ge=1)]


class Schedule(_Section):
    """Which occurrences (1-based) of an event a fault strikes: those listed in ``at``,
    every ``every``-th, all from ``from_n`` on, and each with ``probability`` (a draw that
    depends only on ``seed`` and the occurrence, so a run is reproducible)."""

    at: list[Occurrence] = []
    every: int = Field(default=0, ge=0)
    from_n: int = Field(default=0, ge=0)
    probability: float = Field(default=0.0, ge=0, le=1, allow_inf_nan=False)
    seed: int = 0


def _strikes(value: object) -> object:
    return {"at": value} if isinstance(value, list) else value


Strikes = Annotated[Schedule, BeforeValidator(_strikes)]
"""A :class:`Schedule`, or just the list of occurrences it strikes (its ``at``)."""


class CameraFaults(_Section):
    """Faults of the simulated camera, over its capture attempts (failed ones included)."""

    busy: Strikes = Field(default=Schedule(), description="busy, -110 (transient)")
    error: Strikes = Field(default=Schedule(), description="an error with code error_code")
    error_code: int = Field(default=-1, lt=0, description="gphoto2 code of error: -1, -7 …")
    timeout: Strikes = Field(default=Schedule(), description="-10 after timeout_s")
    timeout_s: float = Field(default=10.0, ge=0, le=3600, allow_inf_nan=False)
    disconnect: Strikes = Field(default=Schedule(), description="the camera goes away, -52")
    disconnect_s: float = Field(
        default=0.0, ge=0, le=3600, allow_inf_nan=False, description="how long it stays away"
    )
    hang: Strikes = Field(default=Schedule(), description="blocks hang_s, then -10")
    hang_s: float = Field(default=60.0, ge=0, le=86400, allow_inf_nan=False)
    storage_full: Strikes = Field(default=Schedule(), description="-3, storage full")
    broken_from: int = Field(default=0, ge=0, description="every attempt from this one fails")
    connect_fail: Strikes = Field(
        default=Schedule(), description="connect attempts that fail, -105"
    )
    config_reject: Strikes = Field(
        default=Schedule(), description="configure calls the camera refuses, -1"
    )


C867_COMMANDS = (
    "#4", "#5", "#7", "#8", "#24", "*IDN?", "ACC", "ACC?", "CST?", "CSV?", "DEC", "DEC?",
    "ERR?", "FRF", "FRF?", "HLP?", "HLT", "HPA?", "LIM?", "MOV", "MOV?", "MVR", "ONT?", "POS",
    "POS?", "RON", "RON?", "SAI?", "SPA", "SPA?", "STP", "SVO", "SVO?", "TMN?", "TMX?",
    "TRS?", "VEL", "VEL?", "VER?",
)  # fmt: skip
"""The GCS 2.0 commands of the emulated C-867 a wire fault may count."""


class WireFault(Schedule):
    """A fault of the emulated C-867 struck at occurrences of one received command.

    ``silence``, ``garbage`` and ``late`` act on the next ``replies`` replies the controller
    sends from the struck command on (its own reply, for a query); ``disconnect`` drops the
    link; ``ont_stuck`` makes ``ONT?`` read 0 until the next motion command; ``motion_error``
    stops the axis with the servo off and error -1024.
    """

    command: str = Field(description="the mnemonic counted, e.g. POS?")
    replies: int = Field(default=1, ge=1, le=100)

    @field_validator("command")
    @classmethod
    def _known_command(cls, value: str) -> str:
        if value not in C867_COMMANDS:
            raise ValueError(f"not a C-867 command (one of {' '.join(C867_COMMANDS)})")
        return value


class LateReply(WireFault):
    """A reply sent ``delay_s`` real seconds late (the host may time out and see it later)."""

    delay_s: float = Field(default=0.5, gt=0, le=60, allow_inf_nan=False)


class C867Faults(_Section):
    """Faults of the C-867: emulated (stage backend ``c867-emulator``, every kind) or
    modelled under the simulated stage (backend ``sim``: ``disconnect``, ``ont_stuck``,
    ``motion_error``, counted on the commands the stage's calls stand for)."""

    silence: list[WireFault] = []
    garbage: list[WireFault] = []
    late: list[LateReply] = []
    disconnect: list[WireFault] = []
    ont_stuck: list[WireFault] = []
    motion_error: list[WireFault] = []


class FaultsSection(_Section):
    """Injected faults of simulated devices, scripted per run."""

    camera: CameraFaults | None = None
    c867: C867Faults | None = None


class Lab(_Section):
    """A whole lab file."""

    lab: LabInfo
    stage: StageSection
    camera: CameraSection
    sim: SimSection = SimSection()
    faults: FaultsSection = FaultsSection()
    monitor: MonitorSection = MonitorSection()
    notify: NotifySection | None = None

    @property
    def simulated(self) -> bool:
        """True when any device is simulated (or emulated)."""
        return self.stage.backend in ("sim", "c867-emulator") or self.camera.backend == "sim"


@dataclass(frozen=True)
class LoadedLab:
    """A validated lab file with its source."""

    source: str
    """The shipped name (``rig``/``sim``) or the path given."""
    lab: Lab
    text: str


def _semantic(file: str, lab: Lab) -> list[Problem]:
    out: list[Problem] = []
    s = lab.stage
    if not s.min_deg < s.max_deg:
        out.append(Problem(file, "stage.max_deg", "must be greater than stage.min_deg"))
    if s.default_speed_deg_s > s.max_speed_deg_s:
        out.append(Problem(file, "stage.default_speed_deg_s", "must not exceed max_speed_deg_s"))
    if lab.faults.camera is not None and lab.camera.backend != "sim":
        out.append(Problem(file, "faults.camera", 'needs camera.backend = "sim"'))
    c867 = lab.faults.c867
    if c867 is not None and s.backend not in ("sim", "c867-emulator"):
        out.append(Problem(file, "faults.c867", 'needs stage.backend = "sim" or "c867-emulator"'))
    elif c867 is not None and s.backend == "sim":
        for kind in ("silence", "garbage", "late"):
            if getattr(c867, kind):
                out.append(
                    Problem(
                        file,
                        f"faults.c867.{kind}",
                        'acts on the wire: needs stage.backend = "c867-emulator"',
                    )
                )
    if lab.notify is not None:
        if lab.notify.command and not lab.notify.command[0]:
            out.append(Problem(file, "notify.command", "the program name is empty"))
        if lab.notify.apprise:
            from labctl.notify import apprise_available

            if not apprise_available():
                out.append(
                    Problem(
                        file,
                        "notify.apprise",
                        "needs the apprise package: pip install 'labctl[notify]'",
                    )
                )
    return out


def shipped_path(name: str) -> Path:
    """Path of a lab file shipped inside the package."""
    ref = importlib.resources.files("labctl") / "labs" / f"{name}.toml"
    return Path(str(ref))


def load_lab(name_or_path: str) -> LoadedLab:
    """Load a shipped lab by name (``rig``, ``sim``) or a lab file by path."""
    if name_or_path in SHIPPED:
        path = shipped_path(name_or_path)
    else:
        path = Path(name_or_path)
        if not path.exists() and "/" not in name_or_path and not name_or_path.endswith(".toml"):
            raise UserError(
                f"{name_or_path}: no such lab file (shipped labs: {', '.join(SHIPPED)})"
            )
    text, data = read_toml(path)
    problems: list[Problem]
    try:
        lab = Lab.model_validate(data)
    except Exception as exc:  # pydantic.ValidationError
        from pydantic import ValidationError

        if not isinstance(exc, ValidationError):
            raise
        problems = pydantic_problems(name_or_path, exc, "lab file format")
        raise InvalidFileError(tuple(problems)) from None
    problems = _semantic(name_or_path, lab)
    if problems:
        raise InvalidFileError(tuple(problems))
    return LoadedLab(name_or_path, lab, text)


def is_lab_data(data: dict[str, object]) -> bool:
    """True when parsed TOML looks like a lab file (it has a ``[lab]`` section)."""
    return "lab" in data


def lab_json_schema() -> dict[str, object]:
    """JSON schema of lab files (for editors: ``#:schema ./lab.schema.json`` in taplo)."""
    schema: dict[str, object] = Lab.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "labctl lab file"
    return schema
