"""Kill, stall, notify, recover, resume: the whole story on the emulated C-867, in figures.

Two runs of the same protocol and seed on the ``sim-c867`` rig (the real C-867 driver over
a pty to the emulator): one uninterrupted, one SIGKILLed after ``--kill-after`` frames while
``labctl serve --lab`` watches it. Prints how long the page took to say ``stalled`` and the
notify command to fire, what ``labctl recover`` did, and, for the resumed run, the commands
the emulator received before the record continued (no FRF, no move), the frame count
against the plan's, and θ against the simulated truth beside the uninterrupted run's.

    python benchmarks/resume.py [--time-scale 1000] [--kill-after 60] [--heartbeat-s 2]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from labctl.lab import shipped_path
from labctl.progress import read_progress
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
MOTION = ("MOV", "MVR", "FRF", "FNL", "FPL", "SVO", "POS", "GOH")


def labctl(*args: str, **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "labctl", *args], text=True, **kw)  # type: ignore[call-overload, no-any-return]


def rms_vs_truth(path: Path, first_row: int = 0) -> tuple[int, float]:
    with open_run(path) as run:
        (av,) = run.avalanches
        assert av.theta_true_deg is not None
        err = (av.theta_deg - av.theta_true_deg)[first_row:]
        good = np.isfinite(err)
        return av.n_frames, float(np.sqrt(np.mean(err[good] ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--time-scale", type=float, default=1000.0)
    ap.add_argument("--kill-after", type=int, default=60, help="frames recorded before the kill")
    ap.add_argument("--heartbeat-s", type=float, default=2.0)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="labctl-resume-"))
    sink = work / "notified.jsonl"
    writer = (
        "import json, os, sys; open(sys.argv[1], 'a').write(json.dumps({k: v for k, v in "
        "os.environ.items() if k.startswith('LABCTL_') and k != 'LABCTL_LOCK_DIR'}) + '\\n')"
    )
    lab = work / "lab.toml"
    command = json.dumps([sys.executable, "-c", writer, str(sink)])
    lab.write_text(
        shipped_path("sim-c867").read_text()
        + f"\n[monitor]\nheartbeat_s = {args.heartbeat_s}\n\n[notify]\ncommand = {command}\n"
    )
    scale = ["--time-scale", f"{args.time_scale:g}"]
    plain_out, killed_out = work / "uninterrupted", work / "killed"
    killed_out.mkdir()
    plain = labctl("run", PROTOCOL, "--lab", str(lab), "--out", str(plain_out), *scale,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    run = labctl("run", PROTOCOL, "--lab", str(lab), "--out", str(killed_out), *scale,
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    server = labctl("serve", str(killed_out), "--port", "0", "--lab", str(lab),
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    assert server.stdout is not None
    url = server.stdout.readline().strip()
    while True:
        sides = [p for p in killed_out.iterdir() if p.is_dir()]
        progress = read_progress(sides[0]) if sides else None
        if progress is not None and progress["frames"] >= args.kill_after:
            break
        time.sleep(0.05)
    run.send_signal(signal.SIGKILL)
    run.wait()
    killed = time.monotonic()
    stalled_after = notified_after = None
    while stalled_after is None or notified_after is None:
        with urllib.request.urlopen(url + "api/runs", timeout=10) as r:
            (doc,) = json.load(r)
        now = time.monotonic() - killed
        if stalled_after is None and doc["status"] == "stalled":
            stalled_after = now
        if notified_after is None and sink.exists() and sink.read_text().strip():
            notified_after = now
        if now > 300:
            break
        time.sleep(0.1)
    server.terminate()
    server.communicate()
    print(f"heartbeat interval {args.heartbeat_s:g} s (stalled after 3 intervals + a dead pid)")
    print(f"kill -9 -> page says stalled after {stalled_after:.1f} s; notify fired after "
          f"{notified_after:.1f} s: {sink.read_text().strip()}")  # fmt: skip

    (run_file,) = killed_out.glob("*.h5")
    rec = subprocess.run([sys.executable, "-m", "labctl", "recover", str(run_file)],
                         capture_output=True, text=True)  # fmt: skip
    print(f"labctl recover (exit {rec.returncode}): {rec.stdout.strip()}")
    verify = subprocess.run([sys.executable, "-m", "labctl", "show", "--verify", str(run_file)],
                            capture_output=True, text=True)  # fmt: skip
    print("  " + next(ln.strip() for ln in verify.stdout.splitlines() if "verify" in ln))
    with open_run(run_file) as r:
        kept = r.avalanches[0].n_frames
        t0 = next(e.time_s for e in r.events if e.step == "tilt" and "t = 0" in e.message)

    t_start = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "labctl", "resume", str(run_file)],
                         capture_output=True, text=True)  # fmt: skip
    print(f"labctl resume (exit {res.returncode}) in {time.monotonic() - t_start:.0f} s: "
          f"{res.stdout.strip().splitlines()[0]}")  # fmt: skip
    with open_run(run_file) as r:
        first_resumed_clock_s = t0 + float(r.avalanches[0].time_s[kept])
        status = r.status
    (log_path,) = run_file.with_suffix("").glob("resumed-*-c867-emulator.jsonl")
    rx = [e for e in map(json.loads, log_path.read_text().splitlines()) if e["dir"] == "rx"]
    before = [e for e in rx if e["clock_s"] < first_resumed_clock_s]
    motion_before = [e["text"] for e in before if e["text"].split()[0] in MOTION]
    frf_all = [e["text"] for e in rx if e["text"].split()[0] == "FRF"]
    print(f"emulator log of the resumed part: {len(rx)} commands received, {len(before)} before "
          f"the record continued; motion or reference commands among them: {motion_before}; "
          f"FRF anywhere: {frf_all}")  # fmt: skip
    plain.wait()
    (plain_file,) = plain_out.glob("*.h5")
    n_plain, rms_plain = rms_vs_truth(plain_file)
    n_res, rms_res = rms_vs_truth(run_file)
    _, rms_after = rms_vs_truth(run_file, kept)
    print(f"resumed run: status {status}, {n_res} frames (plan 400; {kept} before the kill), "
          f"θ vs truth RMS {rms_res:.4f} deg ({rms_after:.4f} deg after the resume)")  # fmt: skip
    print(f"uninterrupted run: {n_plain} frames, θ vs truth RMS {rms_plain:.4f} deg")
    print(f"(files in {work})")


if __name__ == "__main__":
    main()
