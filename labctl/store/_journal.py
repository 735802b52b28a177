"""The run journal: ``DIR/<run-id>/journal.jsonl``, a second, plain-text record of a run.

One JSON object per line, each ending in its own CRC-32: ``{..., "crc": 1234567890}``. The
CRC covers the line's text up to the ``,"crc":`` separator followed by ``}``, so it is checked
on the text as written, without re-serialising. Lines are appended with one ``os.write`` on
an ``O_APPEND`` descriptor and then ``os.fsync``; the writer appends a record's line
*before* it commits the record to the HDF5 file, so the journal can be one record ahead of
the file after a crash, never behind.

Line kinds (field ``"k"``):

* ``run`` — first line: run id, number of drums, creation time, labctl version, the
  protocol text and its SHA-256, the provenance essentials (versions, host, seed, command
  line).
* ``avalanche`` — an avalanche began: ``av`` (1-based index), ``theta_start_deg``,
  ``start_time`` (UTC ISO 8601).
* ``rec`` — one recorded frame: ``av``, ``row`` (0-based within the avalanche), ``time_s``,
  ``seq``, ``theta_deg``, ``sigma_deg``, ``quality``, ``theta_true_deg`` (or null),
  ``stage_deg``, ``frame_size``, ``frame_crc32``. NaN is written as ``null``.
* ``stage`` — one stage sample: ``av``, ``time_s``, ``position_deg``.
* ``event`` — ``time_s``, ``utc``, ``av`` (0 between avalanches), ``step``, ``message``.
* ``end_avalanche`` — ``av``, ``end_time``.
* ``close`` — ``status``, ``reason``, ``end_time``.

A reader skips a line that does not parse or whose CRC does not match (a torn last line
after a power cut) and counts it.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_CRC_SEP = ',"crc":'


def _clean(value: Any) -> Any:
    """NaN/inf floats to None, recursively, so the line is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def encode_line(fields: Mapping[str, Any]) -> bytes:
    """One journal line (UTF-8, ending in ``\\n``) for ``fields`` (must not contain ``crc``)."""
    if "crc" in fields:
        raise ValueError("journal fields must not contain 'crc'")
    body = json.dumps(_clean(fields), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    crc = zlib.crc32(body.encode("utf-8"))
    return (body[:-1] + f"{_CRC_SEP}{crc}}}\n").encode("utf-8")


def decode_line(line: bytes) -> dict[str, Any] | None:
    """Parse one journal line; ``None`` if it is torn, malformed or fails its CRC."""
    try:
        text = line.decode("utf-8").rstrip("\n")
    except UnicodeDecodeError:
        return None
    cut = text.rfind(_CRC_SEP)
    if cut < 0 or not text.endswith("}"):
        return None
    body = text[:cut] + "}"
    try:
        crc = int(text[cut + len(_CRC_SEP) : -1])
        obj = json.loads(body)
    except ValueError:
        return None
    if not isinstance(obj, dict) or zlib.crc32(body.encode("utf-8")) != crc:
        return None
    return obj


@dataclass(frozen=True)
class Journal:
    """What a journal file holds: its good lines in order and how many lines were bad."""

    path: Path
    entries: tuple[dict[str, Any], ...]
    bad_lines: int

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        """The entries whose ``"k"`` is ``kind``, in file order."""
        return [e for e in self.entries if e.get("k") == kind]

    @property
    def header(self) -> dict[str, Any] | None:
        """The ``run`` line, if the journal has one."""
        runs = self.of_kind("run")
        return runs[0] if runs else None

    @property
    def status(self) -> str:
        """``status`` of the last ``close`` line, else ``"running"``."""
        closes = self.of_kind("close")
        return str(closes[-1].get("status", "running")) if closes else "running"

    def records(self) -> dict[tuple[int, int], dict[str, Any]]:
        """``rec`` entries keyed by ``(avalanche, row)`` (a later duplicate wins)."""
        return {(int(e["av"]), int(e["row"])): e for e in self.of_kind("rec")}


def read_journal(path: str | os.PathLike[str]) -> Journal:
    """Read a journal file; raises ``OSError`` only if the file cannot be read at all."""
    p = Path(path)
    data = p.read_bytes()
    entries: list[dict[str, Any]] = []
    bad = 0
    for raw in data.splitlines(keepends=True):
        if not raw.strip():
            continue
        obj = decode_line(raw)
        if obj is None:
            bad += 1
        else:
            entries.append(obj)
    return Journal(p, tuple(entries), bad)


class JournalWriter:
    """Appends lines durably: lines queue up with :meth:`add` and reach the disk together,
    in one ``os.write`` followed by ``os.fsync``, at :meth:`commit`. ``fsync=False`` is only
    for scratch journals that are thrown away (rebuilding a crashed run)."""

    def __init__(self, path: Path, *, fsync: bool = True, append: bool = False) -> None:
        self.path = path
        self._fsync = fsync
        flags = os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC
        if not append:
            flags |= os.O_CREAT | os.O_EXCL
        self._fd: int | None = os.open(path, flags, 0o644)
        self._pending: list[bytes] = []
        self._torn = append
        """``append`` continues an existing journal (a resumed run): its first write starts
        on a fresh line, in case a crash tore the last one."""

    def add(self, fields: Mapping[str, Any]) -> None:
        """Queue one line (encoded now, so a bad value fails here, before any write)."""
        self._pending.append(encode_line(fields))

    def add_many(self, lines: Iterable[Mapping[str, Any]]) -> None:
        for fields in lines:
            self.add(fields)

    @property
    def pending(self) -> Sequence[bytes]:
        return tuple(self._pending)

    def discard_pending(self) -> None:
        """Drop queued lines that were not written (after a failed record)."""
        self._pending.clear()

    def commit(self) -> None:
        """Write every queued line and fsync; raises ``OSError`` (e.g. ENOSPC) unchanged."""
        if self._fd is None:
            raise ValueError(f"journal {self.path} is closed")
        if not self._pending:
            return
        # After a failed, partial write the file ends inside a line: start on a fresh one so
        # only the torn line is lost, not the next one too.
        buf = (b"\n" if self._torn else b"") + b"".join(self._pending)
        view = memoryview(buf)
        self._torn = True
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._torn = False
        if self._fsync:
            os.fsync(self._fd)
        self._pending.clear()

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)
