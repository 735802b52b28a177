"""The reliability campaign: injected faults, SIGKILLs, and what survived.

    python benchmarks/faults.py [--camera-runs N] [--c867-runs N] [--kills N] [--seed S]

**Faults.** Every run is ``labctl run`` (in this process, through the command line's
``main``) with a lab file whose ``[faults]`` section the campaign draws at random (seeded):

* camera runs, on the simulated rig: busy (−110), unspecified (−1) and I/O (−7) errors,
  timeouts, hangs and disconnects of the simulated camera, each striking a capture attempt
  with some probability;
* C-867 runs, on the emulated controller over TCP at ``--time-scale 100``: lost, garbled
  and late replies to ``POS?``, ``ONT?`` and ``ERR?``, dropped links (reconnected), stuck
  ``ONT?``;
* runs with faults no run can survive: a motion error, a link gone for good (pty).

For each run the campaign reads the run file: the faults injected (the runner's last
event), how it ended, the frames captured and recorded, the committed rows (verified
against their CRCs and the journal). A **crash** is an exception out of ``main``, a
traceback on stderr, a ``crash.txt``, a run file left ``"running"``, more than one line on
stderr, or a failed run whose stage stop was not sent while the link was up. **Frames lost**
are frames the camera delivered that are not committed in the run file. A fault is
**survived** when its run completed (the fault absorbed) or ended cleanly (status
``"failed"`` with the reason, stage stop sent — or, with the link gone, said to be
impossible).

**Kills.** ``labctl run --sim`` is killed with SIGKILL at random moments and its run file
checked strictly (``tests/test_reliability_kill.py``, which also explains the check).

Prints one line per run, then the totals. Goal: 0 crashes, 0 frames lost, every kill clean.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import random
import re
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from labctl.cli import main as labctl  # noqa: E402
from labctl.store import open_run  # noqa: E402
from tests.test_reliability_kill import kill_and_check  # noqa: E402

PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")
SIM_SETTINGS = ["sediment.duration_s=40", "record.frames=60", "record.duration_s=3600"]
C867_SETTINGS = ["sediment.duration_s=40", "record.frames=30", "record.duration_s=300"]


@dataclass
class Outcome:
    """What one run did with its faults."""

    name: str
    injected: Counter[str]
    status: str = "?"
    survived: bool = False
    crash: str = ""
    frames_lost: int = 0
    frames: int = 0
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)


def schedule(rng: random.Random, p: float) -> str:
    return f"{{probability = {p:.3f}, seed = {rng.randrange(1 << 30)}}}"


def camera_lab(rng: random.Random) -> str:
    code = rng.choice([-1, -7])
    return f"""
[lab]
name = "campaign-camera"
[stage]
backend = "sim"
[camera]
backend = "sim"
[faults.camera]
busy = {schedule(rng, 0.10)}
error = {schedule(rng, 0.06)}
error_code = {code}
timeout = {schedule(rng, 0.03)}
timeout_s = 10.0
hang = {schedule(rng, 0.02)}
hang_s = 120.0
disconnect = {schedule(rng, 0.03)}
disconnect_s = {rng.uniform(1.0, 60.0):.1f}
"""


def c867_lab(rng: random.Random, link: str = "tcp", extra: str = "") -> str:
    rules = []
    for kind, commands, p in (
        ("silence", ("POS?", "ONT?", "ERR?"), 0.02),
        ("garbage", ("POS?", "ONT?", "ERR?"), 0.02),
        ("late", ("POS?", "ONT?"), 0.015),
        ("disconnect", ("POS?",), 0.04),
        ("ont_stuck", ("ONT?",), 0.01),
    ):
        tables = []
        for command in commands:
            delay = f", delay_s = {rng.uniform(0.05, 0.5):.2f}" if kind == "late" else ""
            seed = rng.randrange(1 << 30)
            tables.append(f'{{command = "{command}", probability = {p}, seed = {seed}{delay}}}')
        rules.append(f"{kind} = [{', '.join(tables)}]")
    body = extra or "\n".join(rules)
    return f"""
[lab]
name = "campaign-c867"
[stage]
backend = "c867-emulator"
emulator_link = "{link}"
reply_timeout_s = 0.2
[camera]
backend = "sim"
[sim]
reference_duration_s = 0.5
[faults.c867]
{body}
"""


def run_once(
    work: Path, name: str, lab_text: str, settings: list[str], scale: float, seed: int
) -> Outcome:
    """One ``labctl run`` with ``lab_text``; classify how it ended."""
    run_dir = work / name
    run_dir.mkdir()
    lab = run_dir / "lab.toml"
    lab.write_text(lab_text)
    argv = ["run", PROTOCOL, "--lab", str(lab), "--out", str(run_dir / "runs")]
    argv += ["--time-scale", f"{scale:g}", "--seed", str(seed)]
    for item in settings:
        argv += ["--set", item]
    out, err = io.StringIO(), io.StringIO()
    outcome = Outcome(name, Counter())
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stderr(err):
            code = labctl(argv, out=out)
    except BaseException as exc:  # a crash, whatever it is
        outcome.crash = f"{type(exc).__name__} out of labctl: {exc}"
        return outcome
    finally:
        outcome.wall_s = time.perf_counter() - t0
    stderr = err.getvalue()
    files = list((run_dir / "runs").glob("*.h5"))
    one_line = len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    if not files and code == 1 and one_line:  # failed cleanly before the run file existed
        outcome.status = "no file"
        outcome.survived = True
        outcome.notes.append(stderr.strip()[:110])
        return outcome
    if len(files) != 1:
        outcome.crash = f"{len(files)} run files (exit {code}): {stderr.strip()}"
        return outcome
    path = files[0]
    side = path.with_name(path.stem)
    with open_run(path) as run:
        outcome.status = run.status
        outcome.frames = run.n_frames
        end = run.events[-1] if run.events else None
        if end is None or end.step != "end":
            outcome.crash = f"no end event (status {run.status})"
            return outcome
        for kind, n in re.findall(r"(c867 \w+|camera \w+) (\d+)", end.message):
            outcome.injected[kind] += int(n)
        frames = re.findall(r"captured (\d+), recorded (\d+)", end.message)
        captured, recorded = (int(v) for v in frames[0]) if frames else (0, 0)
        outcome.frames_lost = max(captured, recorded) - run.n_frames
        if not run.verify().ok:
            outcome.crash = "committed rows fail their CRC or disagree with the journal"
        elif run.status == "running" or (side / "crash.txt").exists():
            outcome.crash = f"status {run.status}, crash.txt {(side / 'crash.txt').exists()}"
        elif "Traceback" in stderr or len(stderr.strip().splitlines()) > 1:
            outcome.crash = f"stderr: {stderr.strip()[:300]}"
        elif run.status == "completed":
            outcome.survived = code == 0
        elif run.status == "failed":
            halted = "stage stop sent" in end.message
            link_gone = "stage stop FAILED" in end.message and "Connection" in run.reason
            outcome.survived = code == 1 and (halted or link_gone)
            outcome.notes.append(run.reason[:110])
            if not outcome.survived:
                outcome.crash = f"failed without a halt: {end.message[:200]}"
        else:
            outcome.crash = f"status {run.status} with exit {code}"
    shutil.rmtree(run_dir)
    return outcome


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera-runs", type=int, default=12)
    ap.add_argument("--c867-runs", type=int, default=10)
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    t_start = time.perf_counter()
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="labctl-campaign-") as tmp:
        work = Path(tmp)
        plans: list[tuple[str, str, list[str], float]] = []
        for i in range(args.camera_runs):
            plans.append((f"camera-{i:02d}", camera_lab(rng), SIM_SETTINGS, 100.0))
        for i in range(args.c867_runs):
            plans.append((f"c867-{i:02d}", c867_lab(rng), C867_SETTINGS, 100.0))
        at = rng.randint(15, 30)
        motion = f'motion_error = [{{command = "POS?", at = [{at}]}}]'
        plans.append(("c867-motion-error", c867_lab(rng, "pty", motion), C867_SETTINGS, 100.0))
        gone = f'disconnect = [{{command = "POS?", at = [{at}]}}]'
        plans.append(("c867-link-gone", c867_lab(rng, "pty", gone), C867_SETTINGS, 100.0))
        head = f"{'run':<20} {'faults':>6} {'status':<10} {'frames':>6} {'lost':>4} {'wall s':>7}"
        print(head + "  note")
        for name, lab_text, settings, scale in plans:
            o = run_once(work, name, lab_text, settings, scale, rng.randrange(1000))
            outcomes.append(o)
            note = o.crash or "; ".join(o.notes)
            print(
                f"{o.name:<20} {sum(o.injected.values()):6d} {o.status:<10} {o.frames:6d} "
                f"{o.frames_lost:4d} {o.wall_s:7.1f}  {note}",
                flush=True,
            )
        kills = []
        for i in range(args.kills):
            delay = rng.uniform(0.0, 0.4) if i % 2 == 0 else rng.uniform(0.4, 3.5)
            kills.append(kill_and_check(work / f"kill-{i:02d}", delay))
    injected: Counter[str] = Counter()
    for o in outcomes:
        injected.update(o.injected)
    total = sum(injected.values())
    absorbed = sum(sum(o.injected.values()) for o in outcomes if o.status == "completed")
    ended = sum(sum(o.injected.values()) for o in outcomes if o.survived and o.status == "failed")
    crashes = [o for o in outcomes if o.crash]
    lost = sum(o.frames_lost for o in outcomes)
    bad_kills = [k for k in kills if not k.ok]
    print(
        "\nfaults injected by kind: " + ", ".join(f"{k} {v}" for k, v in sorted(injected.items()))
    )
    completed = sum(o.status == "completed" for o in outcomes)
    print(f"runs:            {len(outcomes)} ({completed} completed)")
    print(f"faults injected: {total}")
    print(
        f"faults survived: {absorbed + ended}/{total} "
        f"({absorbed} absorbed by completed runs, {ended} ended their run cleanly)"
    )
    print(f"crashes:         {len(crashes)} (goal 0)")
    print(f"frames lost:     {lost} (goal 0)")
    print(
        f"SIGKILLs:        {len(kills)}, clean {len(kills) - len(bad_kills)} (goal all); "
        f"frames acknowledged {sum(k.acknowledged for k in kills)}, all in their files"
        if not bad_kills
        else f"SIGKILLs:        {len(kills)}, FAILED {[(k.delay_s, k.problems) for k in bad_kills]}"
    )
    print(f"wall time:       {time.perf_counter() - t_start:.0f} s")
    return 0 if not crashes and not lost and not bad_kills else 1


if __name__ == "__main__":
    raise SystemExit(main())
