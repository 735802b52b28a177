"""Explicit recovery of a crashed run: :func:`mark_failed` and :func:`mark_interrupted`
rebuild it through the writer into a fresh file closed as ``failed`` or ``interrupted``."""

from __future__ import annotations

import datetime as dt
import math
import os
import shutil
from contextlib import suppress
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from labctl.store._disk import RECORD_MARGIN_BYTES, check_disk_space, fsync_dir
from labctl.store._journal import encode_line
from labctl.store._layout import (
    JOURNAL_NAME,
    RESERVE_NAME,
    RunFileError,
    RunStatus,
    run_dir_path,
    utc_now_iso,
)
from labctl.store._reader import (
    RunFile,
    open_run,
)
from labctl.store._writer import RunWriter, close_fields


def _check_crashed(src: RunFile, p: Path, what: str) -> None:
    """Raise unless ``src`` was left ``running`` by a writer that died and its committed
    data passes its checks (frame CRCs, rows against the journal)."""
    if src.status != "running":
        raise RunFileError(
            f"{p}: status is {src.status!r}; only a crashed run (status 'running', its writer "
            f"gone) {what}"
        )
    report = src.verify()
    if not report.ok:
        raise RunFileError(
            f"{p}: committed data fails its checks (bad frames {list(report.bad_frames)}, "
            f"journal mismatches {list(report.journal_mismatches)[:5]}); the file is left as "
            "it is"
        )


def _rebuild(
    src: RunFile,
    work_dir: Path,
    reason: str,
    note: str,
    status: RunStatus = "failed",
    end_time: str | None = None,
) -> Path:
    """Write the committed content of ``src`` into a fresh run file in ``work_dir``, through
    the same writer (so the layout is identical), closed as ``status``; ``end_time`` (if
    given) ends an avalanche left open and the run."""
    w = RunWriter.__new__(RunWriter)
    w._open(
        src.run_id,
        work_dir,
        src.protocol_text,
        dict(src.provenance),
        src.n_drums,
        expected_bytes=None,
        reserve_bytes=0,
        durable=False,
        start_time=src.start_time,
    )
    for av in src.avalanches:
        w.begin_avalanche(av.theta_start_deg, av.start_time, av.drum_geometry, av.roll_offset_deg)
        for t, pos in zip(av.stage_time_s, av.stage_position_deg, strict=True):
            w.log_stage(float(t), float(pos))
        truth = av.theta_true_deg
        for i in range(av.n_frames):
            stage = float(av.stage_deg[i])
            w.record(
                float(av.time_s[i]),
                av.frame(i),
                av.theta_deg[i],
                av.sigma_deg[i],
                av.quality[i],
                theta_true_deg=None if truth is None else truth[i],
                stage_deg=None if math.isnan(stage) else stage,
                seq=int(av.seq[i]),
            )
        current = w._av
        assert current is not None
        ended = av.end_time or end_time
        w._guarded("ending an avalanche", partial(w._end_avalanche, current, ended))

    def events() -> None:
        for e in src.events:
            w._append_event(e.time_s, e.step, e.message, e.avalanche, e.utc)
        w._append_event(math.nan, "recovery", note, 0)
        w._f.attrs.modify("recovery", note)

    w._guarded("copying the events", events)
    finish_time = src.end_time or end_time
    w._guarded("closing the run", lambda: w._finish(status, reason, finish_time))
    return w.path


def mark_failed(
    path: str | os.PathLike[str], reason: str, *, keep_original: bool = True
) -> Path | None:
    """Close a crashed run (status ``"running"``, writer gone) as ``"failed"``; explicit,
    never automatic.

    A crashed file is not written to again (HDF5 may have left new, uncommitted objects
    beyond the last flushed end of the file, which a write would trip over or overwrite).
    Instead its committed rows — frames, θ, stage log, events, calibration, provenance — are
    copied into a fresh file through the normal writer, with ``status="failed"``, this
    ``reason``, a ``recovery`` event and root ``@recovery`` note. The fresh file takes the
    run file's name; the crashed original moves to ``DIR/<run-id>/crashed-<UTC>.h5``
    (returned) or, with ``keep_original=False``, is deleted. The journal gets a ``close``
    line and the disk reserve is released.

    Every committed frame is checked against its CRC-32, and every row against the journal,
    before anything is copied; a failed check raises and leaves the file untouched. Should
    the process die between the two final renames, the rebuilt file is in
    ``DIR/<run-id>/recovery/`` and the original in ``DIR/<run-id>/crashed-*.h5``.

    Raises :class:`RunFileError` if the file is not a crashed run (any other status), is
    still open by a live writer or fails its checks, :class:`DiskSpaceError` if the folder
    cannot hold the copy.
    """
    if not isinstance(reason, str) or not reason:
        raise ValueError("give the reason the run failed (a non-empty string)")
    return _close_crashed(Path(path), "failed", reason, keep_original=keep_original)


def _close_crashed(
    p: Path,
    status: RunStatus,
    reason: str,
    *,
    keep_original: bool,
    end_time: str | None = None,
) -> Path | None:
    """Rebuild the crashed run ``p`` into a fresh file closed as ``status`` (see
    :func:`mark_failed`); returns where the crashed original was kept, if it was."""
    run_dir = run_dir_path(p)
    work = run_dir / "recovery"
    stamp = utc_now_iso().replace(":", "").replace("-", "")[:15]
    crashed = run_dir / f"crashed-{stamp}Z.h5"
    with open_run(p) as src:
        _check_crashed(src, p, f"can be closed as {status}")
        check_disk_space(p.parent, p.stat().st_size + 4 * RECORD_MARGIN_BYTES)
        frames = src.n_frames
        kept = (
            f"kept {frames} committed frames in {len(src.avalanches)} avalanches and "
            f"{len(src.events)} events"
        )
        where = f"the crashed file is kept as {run_dir.name}/{crashed.name}"
        note = f"rebuilt after a crash on {utc_now_iso()}: {reason}; {kept}; " + (
            where if keep_original else "the crashed file was deleted"
        )
        if work.exists():
            shutil.rmtree(work)  # scratch left by an interrupted earlier attempt
        work.mkdir(parents=True)
        try:
            rebuilt = _rebuild(src, work, reason, note, status, end_time)
        except RunFileError as exc:
            raise RunFileError(f"{p}: recovery failed: {exc}") from exc
    os.replace(p, crashed)
    os.replace(rebuilt, p)
    fsync_dir(run_dir)
    fsync_dir(p.parent)
    shutil.rmtree(work)
    _append_journal(run_dir / JOURNAL_NAME, close_fields(status, reason, end_time or utc_now_iso()))
    with suppress(FileNotFoundError):
        (run_dir / RESERVE_NAME).unlink()
    if keep_original:
        return crashed
    crashed.unlink()
    return None


@dataclass(frozen=True)
class Interruption:
    """What :func:`mark_interrupted` found and wrote."""

    reason: str
    frames: int
    """Frames recorded before the writer died (all kept)."""
    last_frame_utc: str
    """When the last recorded frame was taken ("" if none was)."""
    avalanche: int
    """The avalanche the last frame belongs to (0 if none)."""
    last_time_s: float
    """Its time since that avalanche's tilt, s (NaN if none)."""


def _last_frame(src: RunFile) -> tuple[int, float, str]:
    """``(avalanche, time_s, utc)`` of the last recorded frame, or ``(0, nan, "")``."""
    for av in reversed(src.avalanches):
        if av.n_frames:
            t = float(av.time_s[-1])
            start = dt.datetime.fromisoformat(av.start_time)
            utc = (start + dt.timedelta(seconds=t)).isoformat(timespec="microseconds")
            return av.index, t, utc
    return 0, math.nan, ""


def _append_journal(journal: Path, *lines: dict[str, object]) -> None:
    if not journal.exists():
        return
    fd = os.open(journal, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
    try:
        # Start on a fresh line in case the crash tore the last one.
        os.write(fd, b"\n" + b"".join(encode_line(x) for x in lines))
        os.fsync(fd)
    finally:
        os.close(fd)


def mark_interrupted(path: str | os.PathLike[str], why: str) -> Interruption:
    """Close a run whose writer died (status ``"running"``) as ``"interrupted"``.

    As :func:`mark_failed` does, the crashed file is not written to again (a write could
    trip over what HDF5 left half written at the kill, e.g. a global-heap collection:
    "bad heap index"): its committed frames, rows, events and metadata are copied byte for
    byte into a fresh file by the normal writer, checked first (frame CRCs, rows against
    the journal), and closed as ``interrupted`` with a reason naming ``why`` and the time of
    the last frame, which also ends the avalanche that was open. The fresh file takes the
    run file's name, the crashed one is deleted, the journal gets a ``close`` line and the
    disk reserve is removed; ``labctl resume`` can then continue the cleanly closed file.

    Raises :class:`RunFileError` if the file is not a run left ``running``, is still open by
    a live writer (HDF5's lock) or fails its checks; :class:`DiskSpaceError` if the folder
    cannot hold the copy.
    """
    p = Path(path)
    with open_run(p) as src:
        _check_crashed(src, p, "can be recovered")
        frames = src.n_frames
        av_index, last_t, last_utc = _last_frame(src)
    if frames:
        reason = (
            f"{why}; last frame {frames} at {last_utc} (avalanche {av_index}, t = {last_t:.1f} s)"
        )
    else:
        reason = f"{why}; no frame was recorded"
    _close_crashed(p, "interrupted", reason, keep_original=False, end_time=last_utc or None)
    return Interruption(reason, frames, last_utc, av_index, last_t)
