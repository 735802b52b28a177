"""Names, codes and small value types shared by the run-file writer and reader.

See :mod:`labctl.store` for the file layout and the public API; this module holds what both
sides must agree on: object names, the quality code mapping, the error classes, drum
geometry and UTC time stamps. Pixel coordinates are those of the raw frame (x to the right,
y downwards, pixels); angles are degrees; times are seconds.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FORMAT_VERSION = 1
"""Version of the run-file layout below; readers refuse a newer major layout."""

RunStatus = Literal["running", "completed", "aborted", "failed", "interrupted"]
FINAL_STATUSES: tuple[RunStatus, ...] = ("completed", "aborted", "failed", "interrupted")
"""``interrupted``: the writer died and ``labctl recover`` closed the file (every frame
recorded until then kept); ``labctl resume`` can continue it."""
ALL_STATUSES: tuple[RunStatus, ...] = ("running", *FINAL_STATUSES)

PROTOCOL = "protocol"
PROVENANCE = "provenance"
PROVENANCE_JSON = "json"
EVENTS = "events"
THETA = "theta"
THETA_MAP = "theta_map"
FRAMES = "frames"
STAGE = "stage"
SIMULATION = "simulation"
N_COMMITTED = "n_committed"
"""Attribute holding how many rows of a group's datasets are committed; readers read no more."""
N_AVALANCHES = "n_avalanches"
"""Root attribute: how many avalanche groups are completely created."""

JOURNAL_NAME = "journal.jsonl"
RESERVE_NAME = "disk-reserve.bin"

_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


class RunFileError(Exception):
    """A run file cannot be created, written or read; the message starts with its path."""


class DiskSpaceError(RunFileError):
    """The output folder cannot hold the run (checked up front), or it filled up while
    recording; the message says what the file holds now."""


def run_file_path(out_dir: str | os.PathLike[str], run_id: str) -> Path:
    """``out_dir/<run_id>.h5`` (``run_id`` is validated by :func:`check_run_id`)."""
    check_run_id(run_id)
    return Path(out_dir) / f"{run_id}.h5"


def run_dir_path(run_file: str | os.PathLike[str]) -> Path:
    """The side folder ``DIR/<run-id>/`` next to ``DIR/<run-id>.h5`` (journal, reserve)."""
    p = Path(run_file)
    return p.with_name(p.stem)


def check_run_id(run_id: str) -> None:
    """Raise ``ValueError`` unless ``run_id`` is a safe file name stem.

    Allowed: 1–128 characters from letters, digits, ``.``, ``_`` and ``-``, not starting with
    ``.``, ``_`` or ``-`` (so it can never name a hidden file or look like an option).
    """
    if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
        raise ValueError(
            f"run id {run_id!r} is not allowed: use 1-128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )


def avalanche_name(index: int) -> str:
    """Group name of avalanche ``index`` (1-based): ``avalanche_01`` … ``avalanche_99``,
    ``avalanche_100`` … (read the root ``n_avalanches`` rather than sorting names)."""
    if index < 1:
        raise ValueError(f"avalanche index must be >= 1, got {index}")
    return f"avalanche_{index:02d}"


def drum_name(drum: int) -> str:
    """Per-drum signal name for drum ``drum`` (0-based): ``drum_01``, ``drum_02`` …"""
    return f"drum_{drum + 1:02d}"


def utc_now_iso() -> str:
    """The current UTC time in ISO 8601 with offset, microseconds (``...+00:00``)."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def to_utc_iso(when: datetime | str) -> str:
    """Normalise an aware ``datetime`` or an ISO 8601 string with offset to UTC ISO 8601.

    A naive time (no offset) is refused with ``ValueError``: a run file read years later must
    not depend on the time zone of the computer that wrote it.
    """
    if isinstance(when, str):
        try:
            parsed = datetime.fromisoformat(when)
        except ValueError as exc:
            raise ValueError(f"start time {when!r} is not ISO 8601") from exc
    elif isinstance(when, datetime):
        parsed = when
    else:
        raise TypeError(f"start time must be a datetime or ISO 8601 string, got {when!r}")
    if parsed.tzinfo is None or parsed.utcoffset() is None:
        raise ValueError(f"start time {when!s} has no UTC offset; give an aware time")
    return parsed.astimezone(UTC).isoformat(timespec="microseconds")


@dataclass(frozen=True)
class DrumGeometry:
    """Where the drums are in the raw frame: centres and radii in pixels (x right, y down).

    Drum ``k`` of the θ arrays is drum ``k`` here. Build it from detections or from an
    ``(n_drums, 3)`` array of ``[x_px, y_px, r_px]`` rows with :meth:`from_array`.
    """

    centre_x_px: tuple[float, ...]
    centre_y_px: tuple[float, ...]
    radius_px: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.centre_x_px)
        if n == 0 or len(self.centre_y_px) != n or len(self.radius_px) != n:
            raise ValueError(
                "drum geometry needs equal, non-empty lists of centre x, centre y and radius"
            )
        for r in self.radius_px:
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"drum radius {r!r} px must be a positive number")
        for v in (*self.centre_x_px, *self.centre_y_px):
            if not math.isfinite(v):
                raise ValueError(f"drum centre coordinate {v!r} px is not finite")

    @property
    def n_drums(self) -> int:
        return len(self.radius_px)

    @classmethod
    def from_array(cls, rows: ArrayLike) -> DrumGeometry:
        """From ``(n_drums, 3)`` rows ``[centre_x_px, centre_y_px, radius_px]``."""
        a = np.asarray(rows, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"drum geometry array must be (n_drums, 3), got shape {a.shape}")
        return cls(
            tuple(float(v) for v in a[:, 0]),
            tuple(float(v) for v in a[:, 1]),
            tuple(float(v) for v in a[:, 2]),
        )

    def as_array(self) -> NDArray[np.float64]:
        """``(n_drums, 3)`` rows ``[centre_x_px, centre_y_px, radius_px]``."""
        return np.column_stack(
            [
                np.asarray(self.centre_x_px, dtype=np.float64),
                np.asarray(self.centre_y_px, dtype=np.float64),
                np.asarray(self.radius_px, dtype=np.float64),
            ]
        )


def as_drum_geometry(value: DrumGeometry | ArrayLike) -> DrumGeometry:
    """Accept a :class:`DrumGeometry` or an ``(n_drums, 3)`` array-like."""
    if isinstance(value, DrumGeometry):
        return value
    return DrumGeometry.from_array(value)


def as_roll_deg(roll: ArrayLike, n_drums: int) -> NDArray[np.float64]:
    """Camera roll offset per drum, degrees: one value for all drums or one per drum."""
    a = np.asarray(roll, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n_drums, float(a))
    if a.shape != (n_drums,):
        raise ValueError(f"roll must be one value or {n_drums} values (deg), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("roll offsets (deg) must be finite")
    return a
