"""How fast a second labctl process is refused, and how fast ``stage stop`` halts the owner.

Serves an emulated C-867 on a pty (wall clock), starts ``labctl stage move 900 --speed 30``
as the owner, then times ``labctl stage info`` (refused: exit 3, one line) N times — wall
time from start to exit and the CPU time the refused process used — and finally
``labctl stage stop``: its wall time, and from its start to the HLT the owner sent (the
emulator's line log). Also the baseline: ``python -c pass`` and ``stage info`` with no owner.
Locks go to a temporary folder. Usage: ``python benchmarks/ownership.py [N]``.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labctl.clock import WallClock
from simulators.c867 import C867Config, C867Emulator


def timed(
    cmd: list[str], env: dict[str, str]
) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    """(wall s, CPU s of the child, result)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, res


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    labctl = [sys.executable, "-m", "labctl"]
    config = C867Config(reference_duration_s=0.2)
    with tempfile.TemporaryDirectory() as tmp, C867Emulator(WallClock(), config=config) as em:
        port = em.start_pty()
        lab = Path(tmp) / "bench.toml"
        lab.write_text(
            f'[lab]\nname = "bench"\n[stage]\nbackend = "c867"\nport = "{port}"\n'
            '[camera]\nbackend = "gphoto2"\n'
        )
        env = {**os.environ, "LABCTL_LOCK_DIR": str(Path(tmp) / "locks")}
        wall, cpu, _ = timed([sys.executable, "-c", "pass"], env)
        print(f"python -c pass: {wall:.3f} s wall, {cpu:.3f} s CPU")
        wall, cpu, res = timed([*labctl, "stage", "info", "--lab", str(lab)], env)
        print(f"stage info, no owner: {wall:.3f} s wall, {cpu:.3f} s CPU, exit {res.returncode}")
        owner = subprocess.Popen(
            [*labctl, "stage", "move", "900", "--speed", "30", "--lab", str(lab)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            em.wait_for(lambda log: any(e.text == "MOV 1 900" for e in log), 30.0)
            walls, cpus = [], []
            for _ in range(n):
                wall, cpu, res = timed([*labctl, "stage", "info", "--lab", str(lab)], env)
                walls.append(wall)
                cpus.append(cpu)
            print(f"refused: exit {res.returncode}: {res.stderr.strip()}")
            print(
                f"refusal of stage info while owned, {n} runs: wall median "
                f"{statistics.median(walls):.3f} s (min {min(walls):.3f}, max {max(walls):.3f}), "
                f"CPU median {statistics.median(cpus):.3f} s"
            )
            mark = em.log_mark()
            t_stop = time.monotonic()
            wall, cpu, res = timed([*labctl, "stage", "stop", "--lab", str(lab)], env)
            hlt = [e for e in em.log(mark) if e.text == "HLT 1"]
            print(f"stage stop via the owner: exit {res.returncode}: {res.stdout.strip()}")
            print(f"  stage stop wall {wall:.3f} s (CPU {cpu:.3f} s)")
            if hlt:
                print(f"  stage stop's start to the owner's HLT: {hlt[0].wall_s - t_stop:.3f} s")
            _, err = owner.communicate(timeout=30)
            print(f"  owner exit {owner.returncode}: {err.strip()}")
        finally:
            if owner.poll() is None:
                owner.kill()
                owner.communicate()


if __name__ == "__main__":
    main()
