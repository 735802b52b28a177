"""``labctl run --sim`` killed with SIGKILL at random moments loses no acknowledged frame.

Each kill starts ``labctl run PROTOCOL --sim`` as an operator would, waits until its run
file exists (the journal holds the first event, written after the file was created and
fsynced) — for half of the kills also until the record acknowledged its first frame —
sleeps a random time and sends SIGKILL. What was acknowledged is read from the
run's ``progress.json``, which the runner replaces only after the run file acknowledged a
frame (``RunWriter.record`` returned: journal line, data and committed-row counter fsynced).

The check is strict. The file must open with plain h5py and with labctl's ``open_run``,
still say ``"running"``, hold at least every acknowledged frame (the last one with the
acknowledged avalanche, row and time), and every committed row must agree with the journal
field by field (time, θ, σ, quality, truth, stage angle, frame size and CRC) with each frame
matching its CRC: a torn row cannot pass. The journal may be one record ahead of the file
(its line is written before the HDF5 commit), never more, never behind.

The CI part kills :data:`N_KILLS` times; ``benchmarks/faults.py`` reuses
:func:`kill_and_check` for the long campaign.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
N_KILLS = 12
EARLY_S = 0.4
"""Half the kills come within this time (s) of the run file's creation, when the run is
still stirring, sedimenting, zeroing or tilting, or writing its first frames."""
LATE_S = 3.5
"""The others come up to this time (s) after the record's first acknowledged frame (the
default 400-frame record takes about 40 s on the simulated rig, so no kill meets the end of
the run; timed from the record, not the file, they meet it however loaded the machine)."""
STARTUP_TIMEOUT_S = 60.0


@dataclass
class KillResult:
    """What one kill found."""

    delay_s: float
    step: str
    """The last step the run had announced on stdout."""
    acknowledged: int
    """Frames acknowledged before the kill (from progress.json)."""
    committed: int
    """Frames committed in the run file."""
    journal_records: int
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _wait_for_run_file(out_dir: Path, proc: subprocess.Popen[bytes]) -> Path:
    """The journal of the run once it holds an event (the HDF5 file is then created)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"labctl run ended before it was killed (exit {proc.returncode})")
        for journal in out_dir.glob("*/journal.jsonl"):
            if b'"k":"event"' in journal.read_bytes():
                return journal
        time.sleep(0.005)
    raise AssertionError("labctl run did not create its run file in time")


def _wait_for_frames(journal: Path, frames: int, proc: subprocess.Popen[bytes]) -> None:
    """Until the run's progress file counts ``frames`` acknowledged frames."""
    progress = journal.parent / "progress.json"
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"labctl run ended before it was killed (exit {proc.returncode})")
        try:
            if int(json.loads(progress.read_text())["frames"]) >= frames:
                return
        except (OSError, ValueError, KeyError):
            pass  # not written yet, or replaced while read
        time.sleep(0.005)
    raise AssertionError(f"labctl run did not acknowledge {frames} frames in time")


def kill_and_check(
    out_dir: Path, delay_s: float, protocol: str = PROTOCOL, *, after_frames: int = 0
) -> KillResult:
    """Start ``labctl run PROTOCOL --sim``, SIGKILL it ``delay_s`` after its run file exists
    (and, with ``after_frames``, once that many frames were acknowledged), and check the
    file strictly (see the module docstring)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stdout = out_dir / "stdout.txt"
    with stdout.open("wb") as sink:
        proc = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", protocol, "--sim", "--out", str(out_dir)],
            stdout=sink,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        try:
            journal_path = _wait_for_run_file(out_dir, proc)
            if after_frames:
                _wait_for_frames(journal_path, after_frames, proc)
            time.sleep(delay_s)
            proc.send_signal(signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)
    steps = [
        ln.split("] ")[-1].split()[0].rstrip(":")
        for ln in stdout.read_text().splitlines()
        if ln.startswith("[")
    ]
    return check_killed_run(journal_path, delay_s, steps[-1] if steps else "connect")


def check_killed_run(journal_path: Path, delay_s: float, step: str) -> KillResult:
    """Check the run file beside ``journal_path`` after its writer was killed."""
    side = journal_path.parent
    path = side.parent / f"{side.name}.h5"
    progress_path = side / "progress.json"
    progress = json.loads(progress_path.read_text()) if progress_path.exists() else None
    acknowledged = 0 if progress is None else int(progress["frames"])
    result = KillResult(delay_s, step, acknowledged, 0, 0)
    problems = result.problems

    # Plain h5py, no labctl code: the file opens and its committed rows are whole.
    with h5py.File(path, "r") as f:
        if f.attrs["status"] != "running":
            problems.append(f"plain h5py: status {f.attrs['status']!r}, not 'running'")
        for index in range(1, int(f.attrs["n_avalanches"]) + 1):
            g = f[f"avalanche_{index:02d}"]
            n = int(g.attrs["n_committed"])
            t = g["theta"]["time_s"][:n]
            theta = g["theta"]["theta_deg"][:n]
            if t.shape != (n,) or theta.shape[0] != n:
                problems.append(f"plain h5py: avalanche {index} has fewer rows than committed")
            elif not (np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)):
                problems.append(f"plain h5py: avalanche {index} has bad capture times")

    with open_run(path) as run:
        result.committed = run.n_frames
        if run.status != "running" or not run.crashed:
            problems.append(f"open_run: status {run.status!r} ({run.reason}), not 'running'")
        journal = run.journal()
        assert journal is not None
        records = journal.records()
        result.journal_records = len(records)
        if acknowledged > run.n_frames:
            problems.append(f"{acknowledged} frames acknowledged, {run.n_frames} in the file")
        if progress is not None and int(progress["frames"]) > 0:  # a frame was acknowledged
            av = run.avalanche(int(progress["avalanche"]))
            row = int(progress["row"])
            if row >= av.n_frames or av.time_s[row] != progress["time_s"]:
                problems.append(f"acknowledged frame {progress} is not in the file")
        report = run.verify()
        if report.bad_frames:
            problems.append(f"frames failing their CRC: {report.bad_frames}")
        if report.journal_mismatches:
            problems.append(f"rows disagreeing with the journal: {report.journal_mismatches}")
        if report.journal_missing:
            problems.append(f"committed rows missing from the journal: {report.journal_missing}")
        if len(report.journal_extra) > 1:
            problems.append(f"journal ahead of the file by {report.journal_extra}")
        for av in run.avalanches:
            if not np.all(np.isfinite(av.time_s)):
                problems.append(f"avalanche {av.index}: a committed row has no time")
            if av.theta_deg.shape != (av.n_frames, run.n_drums):
                problems.append(f"avalanche {av.index}: θ rows are not whole")
    return result


def test_sigkill_at_random_moments_loses_no_acknowledged_frame(tmp_path: Path) -> None:
    rng = random.Random(20261213)
    early = [rng.uniform(0.0, EARLY_S) for _ in range(N_KILLS // 2)]
    late = [rng.uniform(0.0, LATE_S) for _ in range(N_KILLS - len(early))]
    results = [kill_and_check(tmp_path / f"kill-{i:02d}", d) for i, d in enumerate(early)]
    results += [
        kill_and_check(tmp_path / f"kill-late-{i:02d}", d, after_frames=1)
        for i, d in enumerate(late)
    ]
    failures = [(r.delay_s, r.step, r.problems) for r in results if not r.ok]
    assert not failures
    # The kills met the run before its first frame and in the middle of the record.
    assert any(r.acknowledged == 0 for r in results)
    assert any(r.acknowledged >= 3 for r in results)
    assert {r.step for r in results} >= {"record"}
