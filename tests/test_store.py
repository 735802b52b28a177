"""Run files: round trip of every field, NeXus layout, recovery, bad files, disk space."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import zlib
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any, NoReturn

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import labctl
from drivers.camera import CameraIdentity
from drivers.stage import StageIdentity
from labctl.store import (
    DiskSpaceError,
    DrumGeometry,
    Quality,
    RunFileError,
    RunWriter,
    _writer,
    check_disk_space,
    collect_provenance,
    estimate_run_bytes,
    mark_failed,
    open_run,
    read_journal,
    software_versions,
)
from labctl.store import _h5tune as store_h5tune
from labctl.store._h5tune import file_sizes
from labctl.store._journal import JournalWriter, decode_line, encode_line

ND = 4
Q_OK = Quality.OK.code
PROTOCOL = 'name = "silica 2.06 um"\n[[avalanche]]\ntheta_start_deg = 32.0\n'
LAB_FILE = '[stage]\nbackend = "sim"\n[camera]\nbackend = "sim"\n'
GEOMETRY = DrumGeometry((100.0, 300.0, 500.0, 700.0), (200.0, 200.0, 210.0, 190.0), (80.0,) * 4)


def _provenance(seed: int | None = 42) -> dict[str, Any]:
    return collect_provenance(
        lab_file_text=LAB_FILE,
        lab_file_path="labs/sim.toml",
        stage_identity=StageIdentity("sim", "C-867.262", serial="0123", firmware="1.2"),
        camera_identity=CameraIdentity("sim", "D7100", serial="42", lens="10x"),
        seed=seed,
        command_line=["labctl", "run", "protocols/silica-2.06um.toml", "--simulate"],
    )


def _frame(i: int, size: int = 5000) -> bytes:
    return i.to_bytes(4, "little") + np.random.default_rng(i).bytes(size - 4)


def _rec(i: int) -> dict[str, Any]:
    theta = np.array([30.0, 31.5, np.nan, 29.25]) - 0.01 * i
    return {
        "time_s": 0.5 * i,
        "raw": _frame(i, 3000 + 97 * i),
        "theta_deg": theta,
        "sigma_deg": np.array([0.1, 0.2, np.nan, 0.15]),
        "quality": np.array(
            [q.code for q in (Quality.OK, Quality.POOR_FIT, Quality.OUT_OF_FRAME, Quality.OK)]
        ),
        "theta_true_deg": theta + 0.02,
        "stage_deg": 32.0 - 0.001 * i,
        "seq": 10 + i,
    }


def _write_two_avalanches(out: Path, run_id: str = "r1") -> Path:
    start = datetime(2026, 5, 9, 9, 30, 0, tzinfo=timezone(timedelta(hours=2)))
    with RunWriter(run_id, out, PROTOCOL, _provenance(), ND) as w:
        w.event(0.0, "start", "run started")
        assert w.begin_avalanche(32.0, start, GEOMETRY, 0.12) == 1
        for t, pos in ((-0.4, 20.0), (-0.2, 26.0), (0.0, 32.0)):
            w.log_stage(t, pos)
        for i in range(5):
            assert w.record(**_rec(i)) == i
        w.event(12.5, "acquire", "gap: camera busy for 2.0 s")
        w.end_avalanche()
        w.begin_avalanche(-28.0, "2026-05-09T08:00:00Z", GEOMETRY.as_array(), [0.1, 0.2, 0.3, 0.4])
        w.record(1.0, b"\xff\xd8tiny\xff\xd9", [1.0] * ND, [0.0] * ND, [0] * ND)
        w.close("completed", "all steps done")
    return out / f"{run_id}.h5"


def test_round_trip_of_every_field(tmp_path: Path) -> None:
    path = _write_two_avalanches(tmp_path)
    with open_run(path) as run:
        assert (run.status, run.reason, run.run_id) == ("completed", "all steps done", "r1")
        assert run.labctl_version == labctl.__version__
        assert run.protocol_text == PROTOCOL
        assert run.n_drums == ND and run.simulated and run.seed == 42
        assert not run.crashed
        assert run.stage_identity["model"] == "C-867.262"
        assert run.stage_identity["serial"] == "0123"
        assert run.camera_identity["lens"] == "10x"
        prov = run.provenance
        assert prov["lab_file_text"] == LAB_FILE and prov["lab_file_path"] == "labs/sim.toml"
        assert prov["command_line"][-1] == "--simulate"
        assert prov["host"] and prov["platform"]
        assert run.versions["h5py"] == h5py.version.version
        assert run.versions["hdf5"] == h5py.version.hdf5_version
        assert run.versions["numpy"] == np.__version__
        assert set(run.versions) >= {"labctl", "python", "pipython", "gphoto2", "libgphoto2"}
        assert [(e.time_s, e.step, e.avalanche) for e in run.events] == [
            (0.0, "start", 0),
            (12.5, "acquire", 1),
        ]
        assert run.events[1].message == "gap: camera busy for 2.0 s"
        assert len(run.avalanches) == 2 and run.n_frames == 6

        a1 = run.avalanche(1)
        assert a1.name == "avalanche_01" and a1.theta_start_deg == 32.0
        assert a1.start_time == "2026-05-09T07:30:00.000000+00:00"  # +02:00 stored as UTC
        assert a1.end_time.endswith("+00:00")
        assert a1.n_frames == 5
        for i in range(5):
            exp = _rec(i)
            assert a1.frame(i) == exp["raw"]
            assert a1.time_s[i] == exp["time_s"]
            np.testing.assert_array_equal(a1.theta_deg[i], exp["theta_deg"])
            np.testing.assert_array_equal(a1.sigma_deg[i], exp["sigma_deg"])
            np.testing.assert_array_equal(a1.quality[i], exp["quality"])
            assert a1.theta_true_deg is not None
            np.testing.assert_array_equal(a1.theta_true_deg[i], exp["theta_true_deg"])
            assert a1.stage_deg[i] == exp["stage_deg"] and a1.seq[i] == exp["seq"]
            assert a1.frame_size_bytes[i] == len(exp["raw"])
            assert a1.frame_crc32[i] == zlib.crc32(exp["raw"])
        assert a1.frame(-1) == _rec(4)["raw"]
        with pytest.raises(IndexError):
            a1.frame(5)
        np.testing.assert_array_equal(a1.stage_time_s, [-0.4, -0.2, 0.0])
        np.testing.assert_array_equal(a1.stage_position_deg, [20.0, 26.0, 32.0])
        assert a1.drum_geometry == GEOMETRY
        np.testing.assert_array_equal(a1.roll_offset_deg, [0.12] * ND)
        assert a1.quality_counts() == {
            "ok": 10,
            "suspension": 0,
            "out_of_frame": 5,
            "poor_fit": 5,
            "missing": 0,
        }
        with pytest.raises(ValueError):
            a1.theta_deg[0, 0] = 0.0  # read-only views of the file

        a2 = run.avalanche(2)
        assert a2.theta_start_deg == -28.0 and a2.start_time.startswith("2026-05-09T08:00:00")
        assert a2.frame(0) == b"\xff\xd8tiny\xff\xd9"
        assert a2.theta_true_deg is not None and np.isnan(a2.theta_true_deg).all()
        assert np.isnan(a2.stage_deg[0])
        assert a2.seq[0] == 5  # default seq: the frame's index in the run
        np.testing.assert_array_equal(a2.roll_offset_deg, [0.1, 0.2, 0.3, 0.4])
        assert a2.n_stage_samples == 0

        summary = run.summary_dict()
        text = json.dumps(summary, allow_nan=False)  # strict JSON: NaN became null
        assert json.loads(text)["avalanches"][0]["theta_last_deg"][2] is None
        assert summary["n_frames"] == 6 and summary["status"] == "completed"
        assert summary["frame_bytes"] == sum(len(_rec(i)["raw"]) for i in range(5)) + 8
        assert summary["avalanches"][0]["duration_s"] == 2.0
        assert summary["journal"]["status"] == "completed"
        assert summary["journal"]["bad_lines"] == 0

        report = run.verify()
        assert report.ok and report.frames_checked == 6 and report.journal_rows_checked == 6
        assert report.journal_extra == ()
    assert not (tmp_path / "r1" / "disk-reserve.bin").exists()


def test_nexus_layout_gives_viewers_a_default_plot(tmp_path: Path) -> None:
    path = _write_two_avalanches(tmp_path)
    with h5py.File(path, "r") as f:
        assert f.attrs["NX_class"] == "NXroot"
        assert f.attrs["status"] == "completed" and f.attrs["labctl_version"] == "0.1.0"
        entry = f[f.attrs["default"]]
        assert entry.name == "/avalanche_01" and entry.attrs["NX_class"] == "NXentry"
        assert entry.attrs["theta_start_deg"] == 32.0
        assert entry.attrs["start_time"] == "2026-05-09T07:30:00.000000+00:00"
        data = entry[entry.attrs["default"]]
        assert data.name == "/avalanche_01/theta" and data.attrs["NX_class"] == "NXdata"
        assert data.attrs["signal"] == "drum_01"
        assert list(data.attrs["auxiliary_signals"]) == ["drum_02", "drum_03", "drum_04"]
        assert list(data.attrs["axes"]) == ["time_s"] and data.attrs["time_s_indices"] == 0
        for k in range(ND):
            sig = data[f"drum_{k + 1:02d}"]
            assert sig.shape == (5,) and sig.attrs["units"] == "deg"
            np.testing.assert_array_equal(sig[()], data["theta_deg"][:, k])
            np.testing.assert_array_equal(data[f"drum_{k + 1:02d}_errors"], data["sigma_deg"][:, k])
        assert data["time_s"].attrs["units"] == "s"
        quality = data["quality"]
        assert h5py.check_enum_dtype(quality.dtype) == {
            "ok": 0,
            "suspension": 1,
            "out_of_frame": 2,
            "poor_fit": 3,
            "missing": 4,
        }
        assert quality.attrs["flag_meanings"] == "ok suspension out_of_frame poor_fit missing"
        heat = entry["theta_map"]
        assert heat.attrs["signal"] == "theta_deg" and list(heat.attrs["axes"]) == [
            "time_s",
            "drum",
        ]
        assert heat["theta_deg"] == data["theta_deg"]  # hard link, not a copy
        assert entry["frames/time_s"] == data["time_s"]
        assert entry["frames/data"].dtype == h5py.vlen_dtype(np.uint8)
        assert entry["frames/data"][1].tobytes() == _rec(1)["raw"]
        assert entry["stage/drum_radius_px"].attrs["units"] == "pixel"
        assert entry["simulation/theta_true_deg"].shape == (5, ND)
        assert np.isnan(f["avalanche_02/simulation/theta_true_deg"][()]).all()
        assert f["protocol"].asstr()[()] == PROTOCOL
        prov = json.loads(f["provenance/json"].asstr()[()])
        assert prov["seed"] == 42
        assert f["provenance/stage"].attrs["model"] == "C-867.262"
        assert f["provenance/versions"].attrs["hdf5"] == h5py.version.hdf5_version
        assert f["provenance/lab_file_text"].asstr()[()] == LAB_FILE
        assert list(f["events/step"].asstr()[()]) == ["start", "acquire"]
        # Group and chunk indexes sized so that they never split while the run is written.
        assert file_sizes(f) == (store_h5tune.SYM_LEAF_K, store_h5tune.ISTORE_K)
        assert f.attrs["hdf5_structure"] == store_h5tune.tuning_text()
        assert f.attrs["recovery"] == ""


def test_context_manager_sets_status_from_how_the_block_ends(tmp_path: Path) -> None:
    with (
        pytest.raises(RuntimeError, match="camera unplugged"),
        RunWriter("boom", tmp_path, PROTOCOL, _provenance(), ND) as w,
    ):
        w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        w.record(**_rec(0))
        raise RuntimeError("camera unplugged")
    with pytest.raises(KeyboardInterrupt), RunWriter("stop", tmp_path, PROTOCOL, _provenance(), ND):
        raise KeyboardInterrupt
    with RunWriter("plain", tmp_path, PROTOCOL, _provenance(None), ND):
        pass
    with open_run(tmp_path / "boom.h5") as run:
        assert run.status == "failed" and run.reason == "RuntimeError: camera unplugged"
        assert run.n_frames == 1 and run.avalanche(1).end_time != ""
    with open_run(tmp_path / "stop.h5") as run:
        assert run.status == "aborted" and "Ctrl-C" in run.reason
    with open_run(tmp_path / "plain.h5") as run:
        assert run.status == "completed" and not run.simulated and run.seed is None
    with RunWriter("real", tmp_path, PROTOCOL, _provenance(None), ND) as w:
        w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        with pytest.raises(ValueError, match="simulated"):
            w.record(**_rec(0))  # carries a ground truth, but real hardware has none
        w.record(**{**_rec(0), "theta_true_deg": None})
    with h5py.File(tmp_path / "real.h5", "r") as f:
        assert "simulation" not in f["avalanche_01"]


def test_invalid_calls_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    with RunWriter("v", tmp_path, PROTOCOL, _provenance(), ND) as w:
        with pytest.raises(ValueError, match="begin_avalanche"):
            w.record(**_rec(0))
        with pytest.raises(ValueError, match="UTC offset"):
            w.begin_avalanche(30.0, datetime(2026, 5, 9, 9, 0), GEOMETRY, 0.0)
        with pytest.raises(ValueError, match="drums"):
            w.begin_avalanche(30.0, datetime.now(UTC), [[1.0, 2.0, 3.0]], 0.0)
        w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        w.record(**_rec(3))
        bad: list[dict[str, Any]] = [
            {**_rec(4), "theta_deg": [1.0, 2.0]},
            {**_rec(4), "theta_deg": [np.inf, 1.0, 1.0, 1.0]},
            {**_rec(4), "quality": [0, 0, 0, 7]},
            {**_rec(4), "quality": [0, 0, 0, 0]},  # 'ok' with a NaN θ
            {**_rec(4), "sigma_deg": [-1.0, 0.1, 0.1, 0.1]},
            {**_rec(4), "time_s": 0.0},  # before the previous frame (1.5 s)
            {**_rec(4), "raw": b""},
        ]
        for kwargs in bad:
            with pytest.raises(ValueError):
                w.record(**kwargs)
        with pytest.raises(ValueError, match="still open"):
            w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        w.record(**_rec(4))
    with open_run(tmp_path / "v.h5") as run:
        assert run.status == "completed" and run.n_frames == 2
        np.testing.assert_array_equal(run.avalanche(1).seq, [13, 14])
    with pytest.raises(RunFileError, match="already exists"):
        RunWriter("v", tmp_path, PROTOCOL, _provenance(), ND)
    with pytest.raises(ValueError):
        RunWriter("../escape", tmp_path, PROTOCOL, _provenance(), ND)
    with pytest.raises(RunFileError, match="closed"):
        w.event(1.0, "x", "after close")


CRASH_WRITER = """
import os, sys
from datetime import UTC, datetime
sys.path.insert(0, {tests!r})
from test_store import GEOMETRY, ND, PROTOCOL, _provenance, _rec
from labctl.store import RunWriter
w = RunWriter({run_id!r}, {out!r}, PROTOCOL, _provenance(), ND)
w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
for i in range(3):
    w.record(**_rec(i))
w.log_stage(9.0, 31.0)  # not committed: no commit point follows
os._exit(0)  # dies like a killed process: no close, no flush
"""


def _crash(out: Path, run_id: str) -> Path:
    code = CRASH_WRITER.format(tests=str(Path(__file__).parent), out=str(out), run_id=run_id)
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    return out / f"{run_id}.h5"


def test_crashed_run_with_damaged_frames_is_not_rebuilt(tmp_path: Path) -> None:
    path = _crash(tmp_path, "damaged")
    blob = bytearray(path.read_bytes())
    blob[bytes(blob).index(_rec(1)["raw"]) + 50] ^= 0x55
    path.write_bytes(bytes(blob))
    with pytest.raises(RunFileError, match="fails its checks") as err:
        mark_failed(path, "writer died")
    assert str(err.value).startswith(str(path)) and "(1, 1)" in str(err.value)
    assert path.read_bytes() == bytes(blob)
    assert not (tmp_path / "damaged" / "recovery").exists()


def test_crashed_run_reads_as_running_and_is_marked_failed_explicitly(tmp_path: Path) -> None:
    path = _crash(tmp_path, "crash")
    with open_run(path) as run:
        assert run.status == "running" and run.crashed and run.reason == ""
        assert run.n_frames == 3 and run.avalanche(1).n_stage_samples == 0
        assert run.avalanche(1).end_time == ""
        assert [run.avalanche(1).frame(i) == _rec(i)["raw"] for i in range(3)] == [True] * 3
        assert run.verify().ok
    assert (tmp_path / "crash" / "disk-reserve.bin").exists()
    crashed_bytes = path.read_bytes()
    original = mark_failed(path, "writer process died")
    assert original is not None and original.parent == tmp_path / "crash"
    assert original.read_bytes() == crashed_bytes  # the crashed file is kept untouched
    with open_run(path) as run:
        assert (run.status, run.reason) == ("failed", "writer process died")
        assert run.n_frames == 3 and run.events[-1].step == "recovery"
        assert "kept 3 committed frames" in run.events[-1].message
        assert original.name in run.recovery
        assert [run.avalanche(1).frame(i) == _rec(i)["raw"] for i in range(3)] == [True] * 3
        np.testing.assert_array_equal(run.avalanche(1).theta_deg[2], _rec(2)["theta_deg"])
        with h5py.File(original, "r") as f:
            assert run.start_time == f.attrs["start_time"]
        assert run.verify().ok
    with h5py.File(path, "r") as f:  # nothing beyond the committed rows is left
        assert f["avalanche_01/frames/data"].shape == (3,)
    assert read_journal(tmp_path / "crash" / "journal.jsonl").status == "failed"
    assert not (tmp_path / "crash" / "disk-reserve.bin").exists()
    assert not (tmp_path / "crash" / "recovery").exists()
    with pytest.raises(RunFileError, match="only a crashed run"):
        mark_failed(path, "twice")


LIVE_WRITER = """
import sys
from labctl.store import RunWriter
w = RunWriter("live", {out!r}, "p", {{}}, 2)
print("READY", flush=True)
sys.stdin.read()
w.close()
"""


def test_live_run_is_refused_with_a_pointer_to_the_journal(tmp_path: Path) -> None:
    code = LIVE_WRITER.format(out=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
        with pytest.raises(RunFileError) as err:
            open_run(tmp_path / "live.h5")
        assert str(err.value).startswith(str(tmp_path / "live.h5"))
        assert "journal.jsonl" in str(err.value)
    finally:
        proc.communicate("", timeout=30)
    with open_run(tmp_path / "live.h5") as run:
        assert run.status == "completed"


def _corruptions(good: bytes, other_hdf5: Path) -> dict[str, bytes | None]:
    half = len(good) // 2
    return {
        "truncated to half": good[:half],
        "last 100 bytes cut": good[:-100],
        "empty": b"",
        "superblock overwritten": b"\x00" * 64 + good[64:],
        "random bytes": np.random.default_rng(1).bytes(len(good)),
        "text file": b"name = 'not a run'\n" * 20,
        "other HDF5 file": other_hdf5.read_bytes(),
        "missing": None,
    }


def test_corrupt_or_truncated_files_raise_one_clear_error(tmp_path: Path) -> None:
    good = _write_two_avalanches(tmp_path / "good").read_bytes()
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(3)
    for name, content in _corruptions(good, other).items():
        path = tmp_path / f"{name.replace(' ', '_')}.h5"
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(RunFileError) as err:
            open_run(path)
        assert str(err.value).startswith(str(path)), (name, str(err.value))
        assert "Traceback" not in str(err.value)
        assert len(str(err.value).splitlines()) <= 2, name


def test_damaged_frame_bytes_are_found_by_verify(tmp_path: Path) -> None:
    path = _write_two_avalanches(tmp_path)
    blob = bytearray(path.read_bytes())
    target = _rec(3)["raw"]
    at = bytes(blob).index(target)
    blob[at + 100] ^= 0xFF
    path.write_bytes(bytes(blob))
    with open_run(path) as run:
        report = run.verify()
    assert not report.ok and report.bad_frames == ((1, 3),)
    assert report.journal_mismatches == ()


def test_journal_is_a_second_record_and_skips_a_torn_line(tmp_path: Path) -> None:
    path = _write_two_avalanches(tmp_path)
    journal_path = tmp_path / "r1" / "journal.jsonl"
    with journal_path.open("ab") as fh:
        fh.write(encode_line({"k": "rec", "av": 1, "row": 9})[:-20])  # torn, no newline
    journal = read_journal(journal_path)
    assert journal.bad_lines == 1
    assert journal.header is not None and journal.header["protocol_text"] == PROTOCOL
    recs = journal.records()
    assert len(recs) == 6 and recs[(1, 2)]["theta_deg"][2] is None
    assert recs[(1, 2)]["frame_crc32"] == zlib.crc32(_rec(2)["raw"])
    lines = journal_path.read_bytes().splitlines()
    assert all(decode_line(line) is not None for line in lines[:-1])
    with open_run(path) as run:
        assert run.verify().ok


@settings(max_examples=60, deadline=None)
@given(
    st.dictionaries(
        st.text(min_size=1, max_size=8).filter(lambda k: k != "crc"),
        st.one_of(
            st.floats(allow_nan=True, allow_infinity=True),
            st.integers(-(2**60), 2**60),
            st.text(max_size=30),
            st.lists(st.floats(allow_nan=True), max_size=12),
        ),
        max_size=6,
    )
)
def test_journal_lines_round_trip_and_reject_any_changed_byte(fields: dict[str, Any]) -> None:
    line = encode_line(fields)
    decoded = decode_line(line)
    assert decoded is not None
    for key, value in fields.items():
        if isinstance(value, float):
            assert decoded[key] == (value if np.isfinite(value) else None)
        elif isinstance(value, list):
            assert decoded[key] == [v if np.isfinite(v) else None for v in value]
        else:
            assert decoded[key] == value
    # A damaged line is rejected (decode_line gives None), whatever byte is hit and however:
    # every position of the line (body, CRC and end), each with several bit flips.
    for pos in range(len(line)):
        for flip in (0x01, 0x20, 0x80, 0xFF):
            changed = bytearray(line)
            changed[pos] ^= flip
            assert decode_line(bytes(changed)) is None, (pos, flip, bytes(changed))


def test_disk_estimate_bounds_the_real_size(tmp_path: Path) -> None:
    n, size = 60, 50_000
    with RunWriter("size", tmp_path, PROTOCOL, _provenance(), ND, reserve_bytes=0) as w:
        w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        for i in range(n):
            w.record(0.5 * i, _frame(i, size), [1.0] * ND, [0.1] * ND, [0] * ND)
    actual = (tmp_path / "size.h5").stat().st_size + (
        tmp_path / "size" / "journal.jsonl"
    ).stat().st_size
    estimate = estimate_run_bytes(n, size, ND)
    assert actual <= estimate <= 1.2 * actual + 2 * 2**20, (actual, estimate)
    assert estimate_run_bytes(2000, 10**6, 12) > 2000 * 10**6
    free = check_disk_space(tmp_path, 1024)
    assert free > 1024
    with pytest.raises(DiskSpaceError) as err:
        check_disk_space(tmp_path / "not-yet", 10**18)
    assert str(err.value).startswith(str(tmp_path / "not-yet")) and "GB" in str(err.value)
    with pytest.raises(DiskSpaceError):
        RunWriter("huge", tmp_path, PROTOCOL, _provenance(), ND, expected_bytes=10**18)
    assert not (tmp_path / "huge.h5").exists() and not (tmp_path / "huge").exists()


def _record_until_disk_full(w: RunWriter, frame_size: int) -> tuple[int, DiskSpaceError]:
    w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
    for i in range(10_000):
        try:
            w.record(0.5 * i, _frame(i, frame_size), [1.0] * ND, [0.1] * ND, [0] * ND)
        except DiskSpaceError as exc:
            return i, exc
    raise AssertionError("the disk never filled")


def _assert_consistent_after_disk_full(path: Path, acked: int, frame_size: int) -> None:
    with open_run(path) as run:
        assert run.status == "failed" and run.reason.startswith("disk full")
        assert run.n_frames == acked
        av = run.avalanche(1)
        assert all(av.frame(i) == _frame(i, frame_size) for i in range(acked))
        assert run.verify().ok
    with h5py.File(path, "r") as f:
        assert f["avalanche_01/frames/data"].shape == (acked,)


def test_disk_full_reported_by_the_os_leaves_a_consistent_failed_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_fsync = os.fsync
    calls = {"n": 0}

    def fsync_fills_disk(fd: int) -> None:
        calls["n"] += 1
        if calls["n"] == 40:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    w = RunWriter("full", tmp_path, PROTOCOL, _provenance(), ND, reserve_bytes=1 << 16)
    monkeypatch.setattr(os, "fsync", fsync_fills_disk)
    acked, exc = _record_until_disk_full(w, 4000)
    monkeypatch.undo()
    assert str(exc).startswith(str(tmp_path / "full.h5"))
    assert "closed with status 'failed'" in str(exc) and f"{acked} committed frames" in str(exc)
    assert w.closed and w.status == "failed"
    _assert_consistent_after_disk_full(tmp_path / "full.h5", acked, 4000)
    with pytest.raises(RunFileError):
        w.record(**_rec(0))


@pytest.fixture
def small_tmpfs(
    tmp_path: Path, environment_unavailable: Callable[[str], NoReturn]
) -> Iterator[Path]:
    """A 6 MiB tmpfs (needs root); the test is skipped where it cannot be mounted (a failure
    under ``LABCTL_REQUIRE_ALL_TESTS``, see conftest)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        environment_unavailable("mounting a tmpfs needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mnt)], capture_output=True
    )
    if done.returncode != 0:
        environment_unavailable(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_full_disk_is_seen_before_the_frame_is_written(small_tmpfs: Path) -> None:
    w = RunWriter("tmpfs", small_tmpfs, PROTOCOL, _provenance(), ND, reserve_bytes=1 << 20)
    acked, exc = _record_until_disk_full(w, 300_000)
    assert 5 <= acked <= 20
    assert str(exc).startswith(str(small_tmpfs / "tmpfs.h5")) and "disk full" in str(exc)
    _assert_consistent_after_disk_full(small_tmpfs / "tmpfs.h5", acked, 300_000)


def test_full_disk_hit_inside_hdf5_is_recovered_with_the_reserve(
    small_tmpfs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(_writer, "free_bytes", lambda path: 2**60)  # skip the early check
    w = RunWriter("enospc", small_tmpfs, PROTOCOL, _provenance(), ND, reserve_bytes=1 << 20)
    acked, exc = _record_until_disk_full(w, 300_000)
    assert acked >= 5 and "disk full while recording frame" in str(exc)
    assert "closed with status 'failed'" in str(exc)
    _assert_consistent_after_disk_full(small_tmpfs / "enospc.h5", acked, 300_000)


class _StopRequestError(Exception):
    """What an operator's stop handler raises (like the runner's ``Interrupted``)."""


def _raise_stop(signum: int, frame: object) -> None:
    raise _StopRequestError(signal.Signals(signum).name)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_stop_signal_during_record_is_delivered_after_the_commit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, signum: signal.Signals
) -> None:
    real_commit = JournalWriter.commit

    def commit_with_signal(self: JournalWriter) -> None:
        signal.raise_signal(signum)  # arrives in the middle of the record
        real_commit(self)

    previous = signal.signal(signum, _raise_stop)
    try:
        w = RunWriter("stopsig", tmp_path, PROTOCOL, _provenance(), ND)
        w.begin_avalanche(30.0, datetime.now(UTC), GEOMETRY, 0.0)
        monkeypatch.setattr(JournalWriter, "commit", commit_with_signal)
        with pytest.raises(_StopRequestError, match=signal.Signals(signum).name):
            w.record(**_rec(0))
        monkeypatch.undo()
    finally:
        signal.signal(signum, previous)
    assert w.committed_frames == 1 and not w.closed
    w.close("aborted", "operator stop")
    with open_run(tmp_path / "stopsig.h5") as run:
        assert run.n_frames == 1 and run.status == "aborted" and run.verify().ok


def test_versions_come_from_metadata_without_importing_hardware_libraries() -> None:
    code = (
        "import sys, json; from labctl.store import software_versions; "
        "v = software_versions(); print(json.dumps([v, 'pipython' in sys.modules]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    versions, pipython_imported = json.loads(out.stdout)
    assert not pipython_imported
    assert versions == software_versions()
    assert versions["python"] == ".".join(str(v) for v in sys.version_info[:3])
