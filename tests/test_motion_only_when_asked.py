"""Motion only when asked: connecting reads, and only the one make-ready operation prepares.

For every backend, ``connect()`` sends queries only and changes nothing on the controller
(so a reconnect or a retried connect can never reference again); ``stage info`` and
``stage stop`` on an unreferenced controller send no SVO, no FRF and no motion command —
the emulated C-867's line log shows every line the real pipython sent over the pty. A run
on an unreferenced axis says so, on the terminal and in the run file, before the reference
move; a run whose connect failed twice references exactly once.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.pi_c867 import C867Stage
from labctl.cli import main
from labctl.clock import VirtualClock, WallClock
from labctl.store import open_run
from simulators.c867 import C867Emulator
from simulators.c867_model import C867Config
from simulators.sim_stage import SimStage

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-4.40um.toml")
QUICK = ["sediment.duration_s=40", "record.frames=4", "record.duration_s=20"]

STATE_CHANGING = ("SVO", "FRF", "RON", "MOV", "MVR", "VEL", "ACC", "DEC", "POS", "SPA")
"""Mnemonics that change the controller (``POS`` without ``?`` sets the position)."""


def mnemonics(lines: list[str]) -> list[str]:
    return [line.split()[0] for line in lines]


def bench_lab(tmp_path: Path, port: str, *, camera_serial: str | None = None) -> Path:
    """A lab file for a C-867 on ``port`` and a gphoto2 camera (by serial when given)."""
    lab = tmp_path / "bench.toml"
    serial = f'serial = "{camera_serial}"\n' if camera_serial is not None else ""
    lab.write_text(
        f'[lab]\nname = "bench"\n[stage]\nbackend = "c867"\nport = "{port}"\n'
        f'reply_timeout_s = 1.0\n[camera]\nbackend = "gphoto2"\n{serial}'
    )
    return lab


def labctl(*args: str) -> subprocess.CompletedProcess[str]:
    """``labctl ARGS`` in a process of its own (locks in the suite's lock folder)."""
    return subprocess.run(
        [sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=60
    )


def test_connect_of_every_backend_changes_nothing() -> None:
    clock = VirtualClock()
    sim = SimStage(clock)
    for _ in range(3):  # connect, close, connect again …
        sim.connect()
        assert not sim.servo_on() and not sim.is_referenced()
        sim.close()
    with C867Emulator(clock, config=C867Config(reference_duration_s=0.05)) as em:
        stage = C867Stage(em.start_pty(), clock=clock, reply_timeout_s=0.5)
        for _ in range(3):
            stage.connect()
            stage.close()
        assert all(m.endswith("?") for m in mnemonics(em.received()))
        assert not em.controller.servo_on and not em.controller.referenced


def test_stage_info_and_stop_on_an_unreferenced_controller_send_only_queries(
    tmp_path: Path,
) -> None:
    with C867Emulator(WallClock(), config=C867Config(reference_duration_s=0.2)) as em:
        lab = bench_lab(tmp_path, em.start_pty())
        info = labctl("stage", "info", "--lab", str(lab))
        assert info.returncode == 0, info.stderr
        assert "referenced             False" in info.stdout
        assert "servo_on               False" in info.stdout
        sent = mnemonics(em.received())
        assert sent and all(m.endswith("?") or m == "#5" for m in sent), sent
        mark = em.log_mark()
        stop = labctl("stage", "stop", "--lab", str(lab))
        assert stop.returncode == 0, stop.stderr
        assert "stopped at 0.0000 deg" in stop.stdout
        sent = mnemonics(em.received(mark))
        assert [m for m in sent if not m.endswith("?") and m != "#5"] == ["HLT"], sent
        assert not any(m in STATE_CHANGING for m in sent)
        assert not em.controller.servo_on and not em.controller.referenced
        # The positive control: stage reference does reference, over the same wire.
        ref = labctl("stage", "reference", "--lab", str(lab))
        assert ref.returncode == 0, ref.stderr
        assert "axis not referenced: running the reference move (FRF)" in ref.stdout
        assert em.controller.referenced and em.controller.servo_on


EMULATED_TCP_LAB = """
[lab]
name = "c867-connect-faults"
[stage]
backend = "c867-emulator"
emulator_link = "tcp"
reply_timeout_s = 0.2
[camera]
backend = "sim"
[sim]
reference_duration_s = 0.5
render_scale = 0.2
[faults.c867]
disconnect = [{command = "*IDN?", at = [1, 2]}]
"""


def test_a_run_whose_connect_failed_twice_references_once_and_says_so_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    lab = tmp_path / "lab.toml"
    lab.write_text(EMULATED_TCP_LAB)
    out_dir = tmp_path / "runs"
    argv = ["run", PROTOCOL, "--lab", str(lab), "--out", str(out_dir), "--time-scale", "100"]
    for item in QUICK:
        argv += ["--set", item]
    out = io.StringIO()
    assert main(argv, out=out) == 0, capsys.readouterr().err
    (path,) = out_dir.glob("*.h5")
    log_text = (out_dir / path.stem / "c867-emulator.jsonl").read_text()
    log = [json.loads(x) for x in log_text.splitlines()]
    rx = [e["text"] for e in log if e["dir"] == "rx"]
    assert rx.count("CSV?") == 3  # two failed connects, then the one that held
    assert rx.count("FRF 1") == 1
    first_change = next(i for i, m in enumerate(mnemonics(rx)) if m in STATE_CHANGING)
    assert rx.index("*IDN?") < first_change
    assert all(m.endswith("?") or m.startswith("#") for m in mnemonics(rx[:first_change]))
    notice = "axis not referenced: running the reference move (FRF)"
    assert notice in out.getvalue()
    with open_run(path) as run:
        events = [e.message for e in run.events]
    said = next(i for i, e in enumerate(events) if notice in e)
    ready = next(i for i, e in enumerate(events) if e.startswith("stage ready: "))
    first_move = next(i for i, e in enumerate(events) if e.startswith("stage ") and "->" in e)
    assert said < ready < first_move
    assert "servo switched on, reference move (FRF) run" in events[ready]


def test_a_stop_asked_for_while_a_run_announces_the_reference_move_prevents_it() -> None:
    from test_engine import make

    from labctl.engine import Interrupted

    eng, _, _, stage, _, _, _, rep = make(["record.frames=5"])
    notes: list[str] = []

    def note(text: str) -> None:  # the operator hits Ctrl-C as the notice appears
        notes.append(text)
        eng.interrupt("SIGINT")

    rep.note = note
    with pytest.raises(Interrupted):
        eng.run()
    assert eng.wait_halted(5.0)
    assert notes and "running the reference move" in notes[0]
    kinds = [kind for _, kind, _ in stage.log]
    assert "reference" not in kinds and "move" not in kinds and "stop" in kinds


def test_a_stop_during_the_reference_move_of_a_run_ends_it_as_interrupted() -> None:
    import threading

    from test_engine import PROTOCOL as ENGINE_PROTOCOL
    from test_engine import FakeCamera, FakeMeter, ListRecorder, StepLog

    from drivers.errors import StageError
    from labctl.clock import ScaledClock
    from labctl.engine import Engine, EngineOptions, Interrupted
    from labctl.protocol import load_protocol

    clock = ScaledClock(1.0)
    stage = SimStage(clock, reference_duration_s=30.0)  # shorter than the 60 s timeout
    loaded = load_protocol(ENGINE_PROTOCOL, ["record.frames=5"])
    camera = FakeCamera(clock, stage, None)
    meter, recorder, reporter = FakeMeter(clock), ListRecorder(), StepLog()
    options = EngineOptions(queue_size=4)
    engine = Engine(loaded, stage, camera, clock, meter, recorder, reporter, options)

    def ctrl_c_while_referencing() -> None:
        for _ in range(500):
            try:
                if stage.is_referencing():
                    break
            except StageError:
                pass  # not connected yet
            threading.Event().wait(0.01)
        engine.interrupt("SIGINT")

    operator = threading.Thread(target=ctrl_c_while_referencing)
    operator.start()
    try:
        with pytest.raises(Interrupted) as interrupted:
            engine.run()
    finally:
        operator.join()
    # Ended by the stop at the next poll, not by the reference timeout 60 s later.
    cause = interrupted.value.__context__
    assert isinstance(cause, StageError) and "reference move was stopped" in str(cause)
    assert engine.wait_halted(5.0)
    assert not stage.is_referencing() and not stage.is_referenced()
    assert not stage.is_moving()


def test_a_stop_aborts_the_c867_reference_wait_at_the_next_poll() -> None:
    import threading

    from drivers.errors import StageError

    with C867Emulator(WallClock(), config=C867Config(reference_duration_s=5.0)) as em:
        stage = C867Stage(em.start_pty(), clock=WallClock(), reply_timeout_s=0.5)
        with stage:
            mark = em.log_mark()

            def stop_while_referencing() -> None:
                em.wait_for(lambda log: any(e.text == "FRF 1" for e in log[mark:]), 5.0)
                stage.stop()

            stopper = threading.Thread(target=stop_while_referencing)
            stopper.start()
            try:
                with pytest.raises(StageError, match="reference move was stopped"):
                    stage.make_ready()
            finally:
                stopper.join()
            assert "HLT 1" in em.received(mark)
            assert not em.controller.referencing and not em.controller.referenced
