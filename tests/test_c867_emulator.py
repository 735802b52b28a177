"""The C-867 GCS emulator on the wire: exact bytes in, exact bytes out (pty and TCP)."""

from __future__ import annotations

import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
import tty
from collections.abc import Iterator

import pytest

from labctl.clock import VirtualClock
from simulators.c867 import (
    C867Emulator,
    GcsFramer,
    format_reply,
)
from simulators.c867_gcs import C867Controller
from simulators.c867_model import C867Config
from simulators.kinematics import AxisKinematics


def _complete(buf: bytes) -> bool:
    """pipython's end-of-reply rule: a lone control byte, or LF not preceded by a space."""
    if len(buf) == 1:
        return buf[0] < 0x20
    return buf.endswith(b"\n") and not buf.endswith(b" \n")


class Wire:
    """A raw client on the emulator's pty slave or TCP port."""

    def __init__(self, fd: int | None = None, sock: socket.socket | None = None) -> None:
        self.fd = fd
        self.sock = sock

    def send(self, data: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(data)
        else:
            assert self.fd is not None
            os.write(self.fd, data)

    def _read(self, timeout_s: float) -> bytes:
        target = self.sock if self.sock is not None else self.fd
        assert target is not None
        ready, _, _ = select.select([target], [], [], timeout_s)
        if not ready:
            return b""
        if self.sock is not None:
            data = self.sock.recv(4096)
            return data if data else b"<EOF>"
        assert self.fd is not None
        try:
            return os.read(self.fd, 4096)
        except OSError:
            return b"<EOF>"

    def reply(self, timeout_s: float = 1.0) -> bytes:
        buf = b""
        deadline = time.monotonic() + timeout_s
        while not _complete(buf):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            chunk = self._read(left)
            if chunk == b"<EOF>":
                return buf + chunk
            buf += chunk
        return buf

    def ask(self, command: bytes) -> bytes:
        self.send(command)
        return self.reply()

    def silent(self, window_s: float = 0.05) -> bool:
        """True if nothing arrives within ``window_s`` real seconds."""
        return self._read(window_s) == b""

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.fd is not None:
            os.close(self.fd)


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture
def kin(clock: VirtualClock) -> AxisKinematics:
    return AxisKinematics(clock, 0.0, 5000.0, 5000.0)


def _open_pty(path: str) -> Wire:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return Wire(fd=fd)


@pytest.fixture
def emu(clock: VirtualClock, kin: AxisKinematics) -> Iterator[C867Emulator]:
    with C867Emulator(clock, kin, C867Config(reference_duration_s=0.4)) as e:
        yield e


@pytest.fixture
def wire(emu: C867Emulator) -> Iterator[Wire]:
    w = _open_pty(emu.start_pty())
    yield w
    w.close()


def _err(wire: Wire) -> int:
    return int(wire.ask(b"ERR?\n").decode())


def _ready(wire: Wire, clock: VirtualClock) -> None:
    """Servo on and referenced."""
    wire.send(b"SVO 1 1\nFRF 1\n")
    assert _err(wire) == 0
    clock.advance_s(0.5)
    assert wire.ask(b"FRF? 1\n") == b"1=1\n"


# -- framing -----------------------------------------------------------------------------
def test_framer_splits_lines_and_single_bytes() -> None:
    f = GcsFramer()
    assert f.feed(b"PO") == []
    assert f.feed(b"S? 1\n") == ["POS? 1"]
    assert f.feed(b"\x18ERR?\n") == ["#24", "ERR?"]
    assert f.feed(b"\x05\x07\x04\x08") == ["#5", "#7", "#4", "#8"]
    assert f.feed(b"MOV 1 3\r\n\n") == ["MOV 1 3"]
    # A control byte inside a pending line belongs to the line.
    assert f.feed(b"X\x05Y\n") == ["X\x05Y"]
    assert format_reply(["1=0.5", "2=1"]) == b"1=0.5 \n2=1\n"
    assert format_reply(["\u00b1"]) == b"\xb1\n"


def test_identity_queries_exact_bytes(wire: Wire) -> None:
    assert wire.ask(b"*IDN?\n") == (
        b"(c)2019 Physik Instrumente (PI) GmbH & Co. KG, C-867.160, 0000000000, 01.022\n"
    )
    idn_field_2 = wire.ask(b"*IDN?\n").decode().split(",")[1].strip()
    assert idn_field_2.startswith("C-867")
    assert wire.ask(b"CSV?\n") == b"2.0\n"
    assert wire.ask(b"SAI?\n") == b"1\n"
    assert wire.ask(b"SAI? ALL\n") == b"1\n"
    assert wire.ask(b"sai? all\n") == b"1\n"
    assert wire.ask(b"CST? 1\n") == b"1=M-660.55\n"
    assert wire.ask(b"CST?\n") == b"1=M-660.55\n"
    assert wire.ask(b"VER?\n") == b"FW_ARM: V01.022 \nlabctl C-867 emulator: 1.0\n"
    assert wire.ask(b"TMN? 1\n") == b"1=-1000000000.000000\n"
    assert wire.ask(b"TMX?\n") == b"1=1000000000.000000\n"
    assert wire.ask(b"LIM? 1\n") == b"1=0\n"
    assert wire.ask(b"TRS? 1\n") == b"1=1\n"
    assert wire.ask(b"SVO? 1\n") == b"1=0\n"
    assert wire.ask(b"RON? 1\n") == b"1=1\n"
    assert wire.ask(b"FRF? 1\n") == b"1=0\n"
    assert wire.ask(b"VEL? 1\n") == b"1=90.000000\n"
    assert wire.ask(b"ACC? 1\n") == b"1=5000.000000\n"
    assert wire.ask(b"DEC? 1\n") == b"1=5000.000000\n"
    assert wire.ask(b"POS? 1 1\n") == b"1=0.000000 \n1=0.000000\n"
    assert _err(wire) == 0


def test_single_byte_commands_and_coalescing(
    wire: Wire, emu: C867Emulator, clock: VirtualClock
) -> None:
    assert wire.ask(b"\x07") == b"\xb1\n"
    assert wire.ask(b"\x05") == b"0\n"
    assert wire.ask(b"\x04") == b"0x0000\n"
    assert wire.ask(b"\x08") == b"0\n"
    # #24 has no reply; the ERR? coalesced behind it in one write answers 10.
    assert wire.ask(b"\x18ERR?\n") == b"10\n"
    assert emu.received()[-2:] == ["#24", "ERR?"]
    wire.send(b"SVO 1 1\n")
    assert wire.ask(b"\x04") == b"0x1000\n"  # servo on, still settling
    clock.advance_s(0.02)
    assert wire.ask(b"\x04") == b"0x9000\n"  # servo on + on target


def test_hlp_has_header_trailer_and_every_command(wire: Wire) -> None:
    raw = wire.ask(b"HLP?\n")
    assert raw.startswith(b"The following commands are valid: \n")
    assert raw.endswith(b" \nend of help\n")
    lines = raw.decode("cp1252").split("\n")[:-1]
    assert all(line.endswith(" ") for line in lines[:-1])
    cmds = {line.split()[0] for line in lines[1:-1]}
    for cmd in (
        "*IDN?", "CSV?", "HLP?", "HPA?", "VER?", "SAI?", "CST?", "ERR?", "SVO", "SVO?",
        "RON", "RON?", "FRF", "FRF?", "POS?", "POS", "MOV", "MOV?", "MVR", "ONT?", "VEL",
        "VEL?", "ACC", "ACC?", "DEC", "DEC?", "TMN?", "TMX?", "SPA?", "SPA", "STP", "HLT",
        "LIM?", "TRS?", "#4", "#5", "#7", "#8", "#24",
    ):  # fmt: skip
        assert cmd in cmds, cmd
    # Commands pitools would call automatically must not be advertised.
    assert not cmds & {"INI", "ONL", "EAX", "RNP", "FPH", "OSN?"}


def test_hpa_types_parse_like_pipython(wire: Wire) -> None:
    raw = wire.ask(b"HPA?\n").decode("cp1252")
    lines = raw.split("\n")[:-1]
    assert lines[0] == "The following parameters are valid: " and lines[-1] == "end of help"
    types = {}
    for line in lines:
        if "=" in line:
            types[int(line.split("=")[0].strip(), 16)] = line.split()[3]
    assert set(types.values()) == {"INT", "FLOAT", "CHAR"}
    assert types[0x0A] == "FLOAT" and types[0x3C] == "CHAR" and types[0x14] == "INT"


def test_spa_decimal_in_hex_out(wire: Wire) -> None:
    assert wire.ask(b"SPA? 1 10\n") == b"1 0xA=720\n"
    assert wire.ask(b"SPA? 1 60\n") == b"1 0x3C=M-660.55\n"
    assert wire.ask(b"SPA? 1 0x3F 1 10\n") == b"1 0x3F=0.02 \n1 0xA=720\n"
    dump = wire.ask(b"SPA?\n").decode().split(" \n")
    assert dump[0].startswith("1 0xA=") and len(dump) == 16
    wire.send(b"SPA 1 73 100\n")
    assert _err(wire) == 0
    assert wire.ask(b"VEL? 1\n") == b"1=100.000000\n"
    wire.send(b"SPA 1 73 1000\n")  # above the maximum velocity 0x0A
    assert wire.silent() and _err(wire) == 17
    wire.send(b"SPA 1 999 1\n")
    assert _err(wire) == 54
    assert wire.ask(b"VEL? 1\n") == b"1=100.000000\n"


# -- the error register ------------------------------------------------------------------
def test_error_register_codes_and_clearing(wire: Wire, clock: VirtualClock) -> None:
    wire.send(b"XYZ 1\n")
    assert wire.silent()
    assert _err(wire) == 2
    assert _err(wire) == 0  # ERR? clears
    wire.send(b"MOV 1 10\n")  # servo off
    assert wire.silent() and _err(wire) == 5
    wire.send(b"SVO 1 1\nMOV 1 10\n")  # servo on, but not referenced
    assert _err(wire) == 5
    wire.send(b"SVO 1 2\n")
    assert _err(wire) == 17
    wire.send(b"MOV 1\n")
    assert _err(wire) == 24
    wire.send(b"MOV 1 abc\n")
    assert _err(wire) == 25
    wire.send(b"VEL 1 9999\n")
    assert _err(wire) == 17
    wire.send(b"VEL 1 -5\n")
    assert _err(wire) == 17
    wire.send(b"MOV 2 1\n")
    assert _err(wire) == 15
    # A bad-axis query stays silent and sets 15.
    wire.send(b"POS? 2\n")
    assert wire.silent(0.1)
    assert _err(wire) == 15
    # Single register: the most recent error wins.
    wire.send(b"XYZ\nMOV 1\n")
    assert _err(wire) == 24
    _ready(wire, clock)
    wire.send(b"MOV 1 2e9\n")
    assert _err(wire) == 7
    wire.send(b"STP\n")
    assert _err(wire) == 10
    wire.send(b"HLT 1\n")
    assert _err(wire) == 10
    wire.send(b"HLT\n")
    assert _err(wire) == 10
    wire.send(b"POS 1 5\n")  # RON is 1
    assert _err(wire) == 34


def test_bad_axis_query_can_reply_for_fast_tests(clock: VirtualClock) -> None:
    with C867Emulator(clock, config=C867Config(reply_to_bad_axis=True)) as e:
        w = _open_pty(e.start_pty())
        try:
            assert w.ask(b"POS? 2\n") == b"2=0\n"
            assert w.ask(b"POS? 1 2\n") == b"1=0.000000 \n2=0\n"
            assert _err(w) == 15
        finally:
            w.close()


def test_referencing_is_busy_then_ready(
    wire: Wire, clock: VirtualClock, kin: AxisKinematics
) -> None:
    wire.send(b"FRF 1\n")
    assert _err(wire) == 5  # servo off
    kin.set_position(12.0)
    wire.send(b"SVO 1 1\nFRF 1\n")
    assert _err(wire) == 0
    assert wire.ask(b"\x07") == b"\xb0\n"
    assert wire.ask(b"\x05") == b"1\n"
    assert wire.ask(b"FRF? 1\n") == b"1=0\n"
    assert wire.ask(b"ONT? 1\n") == b"1=0\n"
    assert wire.ask(b"\x04") == b"0x5000\n"  # servo + referencing
    clock.advance_s(0.39)
    assert wire.ask(b"\x07") == b"\xb0\n"
    clock.advance_s(0.02)
    assert wire.ask(b"\x07") == b"\xb1\n"
    assert wire.ask(b"FRF? 1\n") == b"1=1\n"
    assert wire.ask(b"POS? 1\n") == b"1=0.000000\n"  # value at the reference (0x16)
    # A stop during referencing aborts it: FRF? stays 0.
    wire.send(b"FRF\n")
    assert _err(wire) == 0
    clock.advance_s(0.1)
    wire.send(b"HLT 1\n")
    assert _err(wire) == 10
    clock.advance_s(1.0)
    assert wire.ask(b"FRF? 1\n") == b"1=0\n"
    assert wire.ask(b"\x07") == b"\xb1\n"


def test_motion_on_shared_kinematics(wire: Wire, clock: VirtualClock, kin: AxisKinematics) -> None:
    _ready(wire, clock)
    wire.send(b"VEL 1 720\nMOV 1 4.5e1\n")  # pipython may send exponent form
    assert _err(wire) == 0
    t0 = clock.now_s()
    duration = 2 * math.sqrt(45 * 5000) / 5000  # triangular profile, 0.1897 s
    assert kin.move_end_s() - t0 == pytest.approx(duration)
    assert wire.ask(b"MOV? 1\n") == b"1=45.000000\n"
    assert wire.ask(b"\x05") == b"1\n"
    clock.advance_s(duration / 2)
    assert wire.ask(b"POS? 1\n") == f"1={22.5:.6f}\n".encode()
    assert wire.ask(b"ONT? 1\n") == b"1=0\n"
    assert wire.ask(b"\x04") == b"0x3000\n"  # servo + in motion
    clock.advance_s(duration / 2)
    assert wire.ask(b"POS? 1\n") == b"1=45.000000\n"
    assert wire.ask(b"\x05") == b"0\n"
    assert wire.ask(b"ONT? 1\n") == b"1=0\n"  # still settling (0x3F = 0.02 s)
    clock.advance_s(0.02)
    assert wire.ask(b"ONT? 1\n") == b"1=1\n"
    segs = kin.segments_between(t0, clock.now_s())
    assert segs[-1].target_deg == 45.0 and segs[-1].peak_speed_deg_s() < 720
    # MVR is relative to the target; HLT brakes and the target becomes the rest position.
    wire.send(b"MVR 1 -10\n")
    assert wire.ask(b"MOV? 1\n") == b"1=35.000000\n"
    wire.send(b"MOV 1 1000\n")
    assert _err(wire) == 0  # the line is processed before the clock moves on
    clock.advance_s(0.5)
    wire.send(b"HLT 1\n")
    assert _err(wire) == 10
    stop_at = kin.target_deg()
    assert 35 < stop_at < 1000
    clock.advance_s(1.0)
    assert wire.ask(b"POS? 1\n") == f"1={stop_at:.6f}\n".encode()
    assert wire.ask(b"MOV? 1\n") == f"1={stop_at:.6f}\n".encode()
    assert wire.ask(b"ONT? 1\n") == b"1=1\n"
    # STP freezes the axis at once.
    wire.send(b"MOV 1 0\n")
    assert _err(wire) == 0
    clock.advance_s(0.05)
    here = kin.position_deg()
    wire.send(b"STP\n")
    assert _err(wire) == 10
    clock.advance_s(1.0)
    assert kin.position_deg() == pytest.approx(here)


def test_pos_only_with_ron_0(wire: Wire) -> None:
    wire.send(b"RON 1 0\n")
    assert wire.ask(b"RON? 1\n") == b"1=0\n"
    wire.send(b"POS 1 100\n")
    assert _err(wire) == 0
    assert wire.ask(b"POS? 1\n") == b"1=100.000000\n"
    assert wire.ask(b"FRF? 1\n") == b"1=1\n"  # POS counts as referenced


def test_servo_off_stops_the_axis(wire: Wire, clock: VirtualClock, kin: AxisKinematics) -> None:
    _ready(wire, clock)
    wire.send(b"MOV 1 500\n")
    assert _err(wire) == 0
    clock.advance_s(0.2)
    here = kin.position_deg()
    wire.send(b"SVO 1 0\n")
    assert _err(wire) == 0
    clock.advance_s(1.0)
    assert kin.position_deg() == pytest.approx(here)
    assert wire.ask(b"ONT? 1\n") == b"1=0\n"


# -- faults --------------------------------------------------------------------------------
def test_silence_per_command_and_next_n(wire: Wire, emu: C867Emulator) -> None:
    emu.silence_command("POS?")
    wire.send(b"POS? 1\n")
    assert wire.silent(0.1)
    assert wire.ask(b"ERR?\n") == b"0\n"  # executed, only the reply was lost
    emu.silence_command("POS?", False)
    assert wire.ask(b"POS? 1\n") == b"1=0.000000\n"
    emu.silence_next(2)
    wire.send(b"CSV?\n")
    assert wire.silent()
    wire.send(b"\x07")
    assert wire.silent()
    assert wire.ask(b"CSV?\n") == b"2.0\n"
    assert emu.received()[-3:] == ["CSV?", "#7", "CSV?"]


def test_garbage_late_and_unsolicited_replies(wire: Wire, emu: C867Emulator) -> None:
    emu.garble_next("1=12.5\n2=3\n")
    assert wire.ask(b"POS? 1\n") == b"1=12.5\n2=3\n"
    emu.garble_next("1=0.0\r", count=2)
    assert wire.ask(b"POS? 1\n") == b"1=0.0\r\n"
    assert wire.ask(b"ONT? 1\n") == b"1=0.0\r\n"
    assert wire.ask(b"POS? 1\n") == b"1=0.000000\n"
    emu.delay_next(0.2)
    t0 = time.monotonic()
    wire.send(b"CSV?\nSAI?\n")
    got = wire.reply()
    assert time.monotonic() - t0 >= 0.19
    got += wire.reply(0.2) if got == b"2.0\n" else b""
    assert got == b"2.0\n1\n"  # the prompt reply waits behind the late one
    emu.send_unsolicited("1=99")
    assert wire.reply() == b"1=99\n"


def test_ont_stuck_and_motion_error(wire: Wire, emu: C867Emulator, clock: VirtualClock) -> None:
    _ready(wire, clock)
    emu.set_ont_stuck()
    clock.advance_s(1.0)
    assert wire.ask(b"ONT? 1\n") == b"1=0\n"
    emu.clear_faults()
    assert wire.ask(b"ONT? 1\n") == b"1=1\n"
    wire.send(b"MOV 1 300\n")
    assert _err(wire) == 0
    clock.advance_s(0.1)
    emu.trigger_motion_error()
    assert wire.ask(b"SVO? 1\n") == b"1=0\n"
    assert _err(wire) == -1024
    wire.send(b"MOV 1 0\n")
    assert _err(wire) == 5
    # A scheduled one applies at the first command after its time.
    wire.send(b"SVO 1 1\nMOV 1 0\n")
    emu.schedule_motion_error(clock.now_s() + 0.05)
    assert wire.ask(b"SVO? 1\n") == b"1=1\n"
    clock.advance_s(0.06)
    assert wire.ask(b"SVO? 1\n") == b"1=0\n"
    assert _err(wire) == -1024


def test_pty_disconnect(wire: Wire, emu: C867Emulator) -> None:
    assert wire.ask(b"CSV?\n") == b"2.0\n"
    emu.disconnect()  # returns once the master is closed: the slave hangs up
    with pytest.raises(OSError):
        wire.send(b"CSV?\n")


def test_tcp_transport_and_reconnect(clock: VirtualClock) -> None:
    with C867Emulator(clock) as e:
        port = e.start_tcp(0)
        assert e.address == ("127.0.0.1", port)
        w = Wire(sock=socket.create_connection(("127.0.0.1", port), timeout=2))
        try:
            # Partial writes are reassembled; coalesced single bytes are honoured.
            w.send(b"SV")
            w.send(b"O 1 1\n\x07")
            assert w.reply() == b"\xb1\n"
            assert w.ask(b"SVO? 1\n") == b"1=1\n"
            e.disconnect()
            assert w.reply(1.0) == b"<EOF>"
        finally:
            w.close()
        w2 = Wire(sock=socket.create_connection(("127.0.0.1", port), timeout=2))
        try:
            assert w2.ask(b"SVO? 1\n") == b"1=1\n"  # same controller, state kept
        finally:
            w2.close()


def test_log_has_clock_and_wall_times(wire: Wire, emu: C867Emulator, clock: VirtualClock) -> None:
    clock.advance_s(5.0)
    mark = emu.log_mark()
    w0 = time.monotonic()
    assert wire.ask(b"POS? 1\n") == b"1=0.000000\n"
    assert emu.wait_for(lambda log: len(log) >= mark + 2)
    rx, tx = emu.log(mark)[:2]
    assert (rx.direction, rx.text, tx.direction, tx.text) == ("rx", "POS? 1", "tx", "1=0.000000")
    assert rx.clock_s == 5.0
    assert w0 <= rx.wall_s <= tx.wall_s <= time.monotonic()
    assert emu.transcript(mark)[:2] == [("->", "POS? 1"), ("<-", "1=0.000000")]


def test_controller_without_transport(clock: VirtualClock) -> None:
    c = C867Controller(clock, config=C867Config(disabled_commands=frozenset({"HLT"})))
    assert c.execute("HLT 1") is None and c.execute("ERR?") == ["2"]
    hlp = c.execute("HLP?")
    assert hlp is not None and not any(line.startswith("HLT") for line in hlp)
    assert c.execute("SVO 1 1") is None and c.servo_on
    eight = C867Controller(clock, config=C867Config(velocity_error_code=8))
    assert eight.execute("VEL 1 721") is None and eight.execute("ERR?") == ["8"]
    assert eight.execute("VEL 1 720") is None and eight.execute("VEL?") == ["1=720.000000"]


@pytest.mark.parametrize("mode", ["pty", "tcp"])
def test_run_emulator_prints_where_and_stops_on_sigterm(mode: str) -> None:
    code = (
        "import sys\n"
        "from labctl.clock import WallClock\n"
        "from simulators.c867 import run_emulator\n"
        f"sys.exit(run_emulator({mode!r}, None, sys.stdout, WallClock()))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().strip()
        if mode == "pty":
            assert first.startswith("/dev/")
            w = _open_pty(first)
        else:
            host, port = first.rsplit(":", 1)
            assert host == "127.0.0.1"
            w = Wire(sock=socket.create_connection((host, int(port)), timeout=2))
        try:
            assert w.ask(b"CSV?\n") == b"2.0\n"
        finally:
            w.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
