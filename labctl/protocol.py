"""Protocol files: one TOML file per particle batch, validated strictly.

A protocol says what the sample is (``[batch]``, ``[drum]``) and what a run does (``[stir]``,
``[sediment]``, ``[tilt]``, ``[record]``), with camera and estimation settings and the model
parameters the simulator and the analysis use (``[model]``). Unknown keys are errors, types
are strict (a string is never silently read as a number), and physical sanity is checked:
beads denser than the fluid, angles within ±90°, positive durations and counts, speeds
within the M-660's 720°/s.

Every problem is reported as ``FILE: section.key: what is wrong``. Overrides given on the
command line (``--set record.frames=300``) are applied to the parsed TOML before validation,
so they are validated exactly like the file.

Why this module is long (about 600 lines): it is the one schema of protocol files: a model
per section, the checks across sections, and the capture schedules that those checks
(captures fit in the record, bursts inside it) must compute; the rest of labctl reads
protocols only through it.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from labctl import physics
from labctl.errors import InvalidFileError, Problem, UserError

M660_MAX_SPEED_DEG_S = 720.0

SAMPLE_LIFETIME_S_DEFAULT = 36 * 3600.0
"""How long a filled sample lives by default, s: the seed experiment's samples dried in
less than 48 h; 36 h is a cautious guess until a batch's own lifetime is measured."""

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Speed = Annotated[
    float,
    Field(gt=0, le=M660_MAX_SPEED_DEG_S, allow_inf_nan=False, description="deg/s, M-660 max 720"),
]
Angle = Annotated[float, Field(ge=-90, le=90, allow_inf_nan=False, description="degrees")]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Batch(_Section):
    """The particle batch: beads and the fluid they are suspended in."""

    name: str = Field(min_length=1, description="batch identifier, e.g. silica-2.68um")
    material: str = Field(min_length=1, description="bead material, e.g. silica")
    diameter_um: float = Field(gt=0, le=100, allow_inf_nan=False, description="mean diameter, µm")
    diameter_sd_um: float = Field(ge=0, allow_inf_nan=False, description="diameter spread, µm")
    density_kg_m3: PositiveFloat = Field(description="bead density, kg/m³ (silica 1850)")
    fluid: str = Field(min_length=1, description="suspending fluid, e.g. water")
    fluid_density_kg_m3: PositiveFloat = Field(
        default=physics.WATER_DENSITY_KG_M3, description="fluid density, kg/m³"
    )
    viscosity_pa_s: PositiveFloat = Field(
        default=physics.WATER_VISCOSITY_PA_S, description="fluid viscosity, Pa·s"
    )
    salt_mol_l: float = Field(ge=0, le=5, allow_inf_nan=False, description="NaCl, mol/L")
    temperature_k: float = Field(gt=200, lt=400, allow_inf_nan=False, description="kelvin")


class Drum(_Section):
    """Drum geometry and how full the drums are."""

    diameter_um: PositiveFloat = Field(description="drum diameter D, µm")
    width_um: PositiveFloat = Field(description="drum width (depth along the optical axis), µm")
    fill_fraction: float = Field(
        gt=0, lt=1, allow_inf_nan=False, description="fraction of the drum disc the pile fills"
    )
    count: int = Field(default=12, ge=1, le=12, description="drums in the field of view")


class Stir(_Section):
    """Resuspend the beads by turning the stage."""

    turns: float = Field(gt=0, le=20, allow_inf_nan=False, description="full turns")
    speed_deg_s: Speed


class Sediment(_Section):
    """Let the suspension settle into a flat pile."""

    duration_s: PositiveFloat = Field(description="waiting time, s (~300 s in the lab)")
    watch: bool = Field(
        default=False, description="capture frames while waiting and report when the pile formed"
    )
    watch_interval_s: PositiveFloat = Field(default=15.0, description="s between watch frames")


class Tilt(_Section):
    """Tilt quickly to θ_start (or to each θ_start of a series)."""

    theta_start_deg: Angle | list[Angle] = Field(
        description="tilt angle, degrees; a list runs a series of avalanches"
    )
    speed_deg_s: Speed

    @field_validator("theta_start_deg")
    @classmethod
    def _non_empty(cls, v: float | list[float]) -> float | list[float]:
        if isinstance(v, list) and not v:
            raise ValueError("the list of tilt angles is empty")
        return v

    @property
    def angles_deg(self) -> list[float]:
        """The series of θ_start, degrees (one element for a single avalanche)."""
        return (
            list(self.theta_start_deg)
            if isinstance(self.theta_start_deg, list)
            else [self.theta_start_deg]
        )


class Burst(_Section):
    """A run of captures close together during the record, for displacement maps."""

    at_s: PositiveFloat = Field(description="time of the burst's first capture after the tilt, s")
    frames: int = Field(ge=2, le=10_000, description="captures in the burst")
    interval_s: PositiveFloat = Field(
        description="time between the burst's captures, s (at least the camera's cycle)"
    )

    @property
    def end_s(self) -> float:
        """Time of the burst's last capture, s."""
        return self.at_s + (self.frames - 1) * self.interval_s

    def times_s(self) -> NDArray[np.float64]:
        """The burst's capture times after the tilt, s."""
        return np.asarray(self.at_s + self.interval_s * np.arange(self.frames), dtype=np.float64)


class Record(_Section):
    """Capture frames after the tilt."""

    duration_s: PositiveFloat = Field(description="recording time after the tilt, s")
    frames: int = Field(ge=2, le=1_000_000, description="number of captures")
    schedule: Literal["dense-then-log", "log", "linear"] = Field(
        description="spacing of the captures in time: dense-then-log = every min_interval_s "
        "(the camera's cycle) at first, then log-spaced, the spacing continuous where they meet"
    )
    first_s: PositiveFloat = Field(
        default=0.2, description="time of the first capture after the tilt ended, s"
    )
    min_interval_s: float | None = Field(
        default=None,
        ge=0,
        allow_inf_nan=False,
        description="shortest time between captures, s; absent: the lab camera's capture "
        "cycle (as dense as the camera allows)",
    )
    stop_below_deg: float | None = Field(
        default=None,
        gt=0,
        le=90,
        allow_inf_nan=False,
        description="stop early once every drum is below this |θ|, degrees",
    )
    bursts: list[Burst] = Field(
        default_factory=list,
        description="runs of close captures during the record (displacement maps), added "
        "to the schedule's frames",
    )


class Sample(_Section):
    """The filled drums as a sample: how long they can be measured."""

    lifetime_s: PositiveFloat = Field(
        default=SAMPLE_LIFETIME_S_DEFAULT,
        description="time after which the filled drums are no longer measurable (they dry), "
        "s, counted from the start of the run; the plan warns when a record goes past it",
    )


class CameraSection(_Section):
    """Camera settings (Nikon widget values; the simulated camera honours them too)."""

    iso: int = Field(default=200, ge=50, le=25600)
    shutter_s: PositiveFloat = Field(default=0.01, description="exposure time, s")
    f_number: float | None = Field(default=None, gt=0, description="None for a non-CPU adapter")
    image_quality: Literal["JPEG Basic", "JPEG Normal", "JPEG Fine"] = "JPEG Fine"


class Estimation(_Section):
    """θ-estimation settings."""

    fit_fraction: float = Field(
        default=0.7, gt=0.2, le=1.0, allow_inf_nan=False, description="central part of the chord"
    )
    roll: Literal["auto", "global", "per_drum", "none"] = Field(
        default="auto", description="camera-roll calibration on the flat pile"
    )
    drum_map: str | None = Field(
        default=None,
        min_length=1,
        description="drum map (JSON, labctl estimate --write-drums) used instead of finding drums",
    )


class Model(_Section):
    """The simulated world's physics (the analysis does not use it: it fits its own)."""

    law: physics.CreepLaw = Field(
        default=physics.LAW_DEFAULT,
        description='creep law: "tan" (the experiment\'s) or its "small_angle" limit',
    )
    alpha: float = Field(default=physics.ALPHA_DEFAULT, gt=0, le=20, allow_inf_nan=False)
    theta_c_deg: float | None = Field(
        default=None,
        gt=0,
        lt=90,
        allow_inf_nan=False,
        description="θ_c, degrees; default 8 in water, 15 in 1e-2 mol/L NaCl",
    )
    tau_prefactor: PositiveFloat = physics.TAU_PREFACTOR_DEFAULT
    tau_fast_s: PositiveFloat = physics.TAU_FAST_S_DEFAULT
    n_fast: float = Field(default=physics.N_FAST_DEFAULT, ge=0.5, le=4, allow_inf_nan=False)
    fast_transition_deg: float = Field(
        default=physics.FAST_TRANSITION_DEG_DEFAULT,
        gt=0,
        le=5,
        allow_inf_nan=False,
        description="width above θ_c over which the creep rate hands over to the flow law, deg",
    )
    scatter_fraction: float = Field(default=0.03, ge=0, le=0.3, allow_inf_nan=False)


class Protocol(_Section):
    """A whole protocol file."""

    batch: Batch
    drum: Drum
    stir: Stir
    sediment: Sediment
    tilt: Tilt
    record: Record
    sample: Sample = Sample()
    camera: CameraSection = CameraSection()
    estimation: Estimation = Estimation()
    model: Model = Model()

    @property
    def theta_c_deg(self) -> float:
        """θ_c in effect: the model's value, or the experiment's value for this salt."""
        if self.model.theta_c_deg is not None:
            return self.model.theta_c_deg
        default = physics.default_theta_c_deg(self.batch.salt_mol_l)
        if default is None:  # excluded by semantic_problems
            raise ValueError("model.theta_c_deg is required for this salt concentration")
        return default

    @property
    def delta_rho_kg_m3(self) -> float:
        """Bead minus fluid density, kg/m³."""
        return self.batch.density_kg_m3 - self.batch.fluid_density_kg_m3


@dataclass(frozen=True)
class LoadedProtocol:
    """A validated protocol with the text it came from (after overrides)."""

    path: str
    protocol: Protocol
    text: str
    """TOML text of the protocol as run: the file itself, or a re-serialisation with the
    overrides applied (so a run file always holds exactly what ran)."""
    overrides: tuple[str, ...] = ()


# -- overrides ----------------------------------------------------------------------------


def parse_override(item: str) -> tuple[list[str], Any]:
    """Split ``section.key=value`` into a key path and a TOML value.

    The value is read as a TOML value (``300``, ``0.5``, ``true``, ``[10, 15]``, ``"x"``);
    anything that is not valid TOML is taken as a bare string (``batch.name=my-batch``).
    """
    if "=" not in item:
        raise UserError(f"--set {printable(item)}: expected key.path=value")
    key, raw = item.split("=", 1)
    path = [p.strip() for p in key.strip().split(".")]
    if not path or any(not p for p in path):
        raise UserError(f"--set {printable(item)}: expected key.path=value with a dotted key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_overrides(data: Mapping[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``key.path=value`` override set."""
    out: dict[str, Any] = copy.deepcopy(dict(data))
    for item in overrides:
        path, value = parse_override(item)
        node: dict[str, Any] = out
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise UserError(f"--set {printable(item)}: {printable(part)} is not a section")
            node = child
        node[path[-1]] = value
    return out


# -- loading -------------------------------------------------------------------------------


_UNION_BRANCHES = ("float", "list[float]", "list[constrained-float]", "constrained-float")
"""How pydantic names the branches of a number-or-list field in an error's location."""


def printable(text: str) -> str:
    """``text`` with line breaks and other control characters escaped (one-line messages)."""
    return text if text.isprintable() else text.encode("unicode_escape").decode("ascii")


def _loc(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts[-1:] = [f"{parts[-1]}[{p}]"] if parts else [f"[{p}]"]
        elif p in _UNION_BRANCHES:
            continue  # union branch names add nothing for the user
        else:
            parts.append(printable(str(p)))
    return ".".join(parts)


def pydantic_problems(
    file: str, exc: ValidationError, fmt: str = "protocol format"
) -> list[Problem]:
    seen: set[tuple[str, str]] = set()
    out: list[Problem] = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        # For the number-or-list union keep one message per field.
        field = _loc(loc)
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = f"unknown key (not part of the {fmt})"
        elif err["type"] == "missing":
            msg = "required key is missing"
        inp = err.get("input")
        # A number-or-list field reports both union branches; keep the one that applies.
        in_union = any(p in _UNION_BRANCHES for p in loc)
        if (
            in_union
            and err["type"] == "list_type"
            and not isinstance(inp, list)
            and any(e["loc"][:2] == loc[:2] and e["type"] != "list_type" for e in exc.errors())
        ):
            continue
        if in_union and err["type"] in ("float_type", "float_parsing") and isinstance(inp, list):
            continue
        if err["type"] not in ("missing", "extra_forbidden") and not isinstance(inp, dict):
            msg = f"{msg} (got {inp!r})"
        key = (field, msg)
        if key not in seen:
            seen.add(key)
            out.append(Problem(file, field, msg))
    return out


def semantic_problems(file: str, p: Protocol) -> list[Problem]:
    """Physical and cross-field sanity checks that single-field types cannot express."""
    out: list[Problem] = []
    b = p.batch
    if b.density_kg_m3 <= b.fluid_density_kg_m3:
        out.append(
            Problem(
                file,
                "batch.density_kg_m3",
                f"beads ({b.density_kg_m3:g} kg/m³) must be denser than the fluid "
                f"({b.fluid_density_kg_m3:g} kg/m³) to sediment",
            )
        )
    if b.diameter_sd_um >= b.diameter_um:
        out.append(
            Problem(file, "batch.diameter_sd_um", "spread must be smaller than the diameter")
        )
    if p.drum.diameter_um <= 5 * b.diameter_um:
        out.append(Problem(file, "drum.diameter_um", "drum must be many bead diameters across"))
    if p.model.theta_c_deg is None and physics.default_theta_c_deg(b.salt_mol_l) is None:
        out.append(
            Problem(
                file,
                "model.theta_c_deg",
                f"required: θ_c is known only for pure water (8°) and 1e-2 mol/L NaCl (15°), "
                f"not for {b.salt_mol_l:g} mol/L",
            )
        )
    r = p.record
    if r.first_s >= r.duration_s:
        out.append(Problem(file, "record.first_s", "first capture must come before the end"))
    elif (
        r.min_interval_s is not None
        and r.min_interval_s * (r.frames - 1) > r.duration_s - r.first_s
    ):
        out.append(
            Problem(
                file,
                "record.frames",
                f"{r.frames} captures at least {r.min_interval_s:g} s apart do not fit in "
                f"{r.duration_s - r.first_s:g} s",
            )
        )
    angles = p.tilt.angles_deg
    if any(a == 0 for a in angles):
        out.append(Problem(file, "tilt.theta_start_deg", "a tilt of 0° starts no avalanche"))
    previous_end = -math.inf
    for k, burst in enumerate(sorted(r.bursts, key=lambda x: x.at_s)):
        where = f"record.bursts[{r.bursts.index(burst)}]"
        if r.min_interval_s is not None and burst.interval_s < r.min_interval_s:
            out.append(
                Problem(
                    file,
                    f"{where}.interval_s",
                    f"{burst.interval_s:g} s is shorter than the camera's cycle "
                    f"(record.min_interval_s = {r.min_interval_s:g} s)",
                )
            )
        if burst.end_s > r.duration_s:
            out.append(
                Problem(
                    file,
                    f"{where}.frames",
                    f"the burst ends at {burst.end_s:g} s, after the record",
                )
            )
        if k and burst.at_s <= previous_end + (r.min_interval_s or 0.0):
            out.append(Problem(file, f"{where}.at_s", "bursts must not overlap"))
        previous_end = burst.end_s
    if r.stop_below_deg is not None and any(abs(a) <= r.stop_below_deg for a in angles):
        out.append(
            Problem(
                file,
                "record.stop_below_deg",
                "must be below every |theta_start_deg|, or the record stops at once",
            )
        )
    return out


def validate_data(file: str, data: Mapping[str, Any]) -> tuple[Protocol | None, list[Problem]]:
    """Validate parsed TOML; return the protocol (or None) and every problem found."""
    try:
        proto = Protocol.model_validate(dict(data))
    except ValidationError as exc:
        return None, pydantic_problems(file, exc)
    problems = semantic_problems(file, proto)
    return (None if problems else proto), problems


def read_toml(path: str | Path) -> tuple[str, dict[str, Any]]:
    """Read a TOML file; a missing file or a syntax error is a :class:`UserError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read: {exc}") from None
    try:
        return text, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidFileError((Problem(str(path), "", f"TOML syntax error: {exc}"),)) from None


def load_protocol(path: str | Path, overrides: Iterable[str] = ()) -> LoadedProtocol:
    """Load and validate a protocol file; raise :class:`InvalidFileError` listing problems."""
    overrides = tuple(overrides)
    text, data = read_toml(path)
    data = apply_overrides(data, overrides)
    proto, problems = validate_data(str(path), data)
    if proto is None:
        raise InvalidFileError(tuple(problems))
    if overrides:
        text = dump_toml(data) + "".join(f"# --set {o}\n" for o in overrides)
    return LoadedProtocol(str(path), proto, text, overrides)


def dump_toml(data: Mapping[str, Any]) -> str:
    """Serialise the (two-level) protocol mapping back to TOML."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines: list[str] = []
    for key, val in data.items():
        if not isinstance(val, dict):
            lines.append(f"{key} = {value(val)}")
    for key, val in data.items():
        if isinstance(val, dict):
            lines.append(f"\n[{key}]")
            lines.extend(f"{k} = {value(v)}" for k, v in val.items())
    return "\n".join(lines).lstrip("\n") + "\n"


def json_schema() -> dict[str, Any]:
    """JSON schema of protocol files (for editors such as VS Code's Even Better TOML)."""
    schema = Protocol.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "labctl protocol"
    return schema


# -- what follows from a protocol ----------------------------------------------------------


def pile_model(p: Protocol) -> physics.PileModel:
    """The batch's relaxation model (nominal, without drum-to-drum scatter)."""
    return physics.PileModel.from_particles(
        diameter_m=p.batch.diameter_um * 1e-6,
        delta_rho_kg_m3=p.delta_rho_kg_m3,
        temperature_k=p.batch.temperature_k,
        drum_diameter_m=p.drum.diameter_um * 1e-6,
        viscosity_pa_s=p.batch.viscosity_pa_s,
        alpha=p.model.alpha,
        theta_c_rad=math.radians(p.theta_c_deg),
        tau_prefactor=p.model.tau_prefactor,
        tau_fast_s=p.model.tau_fast_s,
        n_fast=p.model.n_fast,
        law=p.model.law,
        fast_transition_rad=math.radians(p.model.fast_transition_deg),
    )


def derived(p: Protocol) -> dict[str, float]:
    """The numbers ``labctl validate --json`` reports for a protocol."""
    d_m = p.batch.diameter_um * 1e-6
    drho = p.delta_rho_kg_m3
    model = pile_model(p)
    return {
        "peclet": model.peclet,
        "tau_s": model.tau_s,
        "settling_speed_um_s": physics.settling_speed_m_s(d_m, drho, p.batch.viscosity_pa_s) * 1e6,
        "gravitational_length_um": physics.gravitational_length_m(d_m, drho, p.batch.temperature_k)
        * 1e6,
        "creep_slope_deg_per_decade": model.log_slope_deg_per_decade(),
        "theta_c_deg": p.theta_c_deg,
    }


def capture_times_s(r: Record, capture_cycle_s: float = 0.0) -> NDArray[np.float64]:
    """Capture times after the tilt, s: log- or linearly spaced from ``first_s`` to the
    duration, never closer than ``min_interval_s`` (absent: the camera's ``capture_cycle_s``;
    early log captures are pushed later), with the record's bursts in place of the
    schedule's captures that fall within their spans (a burst faster than that spacing is
    stretched to it)."""
    spacing_s = capture_cycle_s if r.min_interval_s is None else r.min_interval_s
    t = _schedule_s(r, spacing_s)
    if not r.bursts:
        return t
    for b in r.bursts:
        t = t[(t < b.at_s - spacing_s) | (t > b.end_s + spacing_s)]
    t = np.sort(np.concatenate([t, *(b.times_s() for b in r.bursts)]))
    steps = np.arange(t.size) * spacing_s
    return np.asarray(np.maximum.accumulate(t - steps) + steps, dtype=np.float64)


def _schedule_s(r: Record, spacing_s: float) -> NDArray[np.float64]:
    """The schedule's capture times without bursts, s."""
    if r.schedule == "dense-then-log":
        return dense_then_log_s(r.first_s, r.duration_s, r.frames, spacing_s)
    if r.schedule == "log":
        t = np.geomspace(r.first_s, r.duration_s, r.frames)
    else:
        t = np.linspace(r.first_s, r.duration_s, r.frames)
    # t'_i = max_{j<=i} (t_j + (i - j)·m): the running maximum, vectorised.
    steps = np.arange(t.size) * spacing_s
    return np.asarray(np.maximum.accumulate(t - steps) + steps, dtype=np.float64)


def dense_then_log_s(
    first_s: float, duration_s: float, frames: int, spacing_s: float
) -> NDArray[np.float64]:
    """``frames`` capture times from ``first_s`` to ``duration_s``, s: every ``spacing_s`` at
    first, then log-spaced, switching where the log spacing has grown to ``spacing_s``.

    With k dense captures the log part runs from T = first_s + k·spacing_s with ratio
    1 + spacing_s / T at least, so the spacing never drops below ``spacing_s`` and the
    density per decade of time is continuous at T. k is the smallest count for which the
    log part still reaches ``duration_s``; when no k fits, the captures are simply
    ``spacing_s`` apart.
    """
    n = frames
    if spacing_s <= 0:
        return np.asarray(np.geomspace(first_s, duration_s, n), dtype=np.float64)
    k = np.arange(n - 1)
    t_k = first_s + k * spacing_s
    reach = np.log(t_k) + (n - 1 - k) * np.log1p(spacing_s / t_k)
    fits = np.nonzero(reach <= math.log(duration_s))[0]
    if fits.size == 0:
        return np.asarray(first_s + np.arange(n) * spacing_s, dtype=np.float64)
    dense = int(fits[0])
    t_join = first_s + dense * spacing_s
    head = first_s + np.arange(dense) * spacing_s
    tail = np.geomspace(t_join, duration_s, n - dense)
    return np.asarray(np.concatenate([head, tail]), dtype=np.float64)
