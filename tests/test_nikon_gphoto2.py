"""The gphoto2 backend end to end against libgphoto2's virtual camera, plus its pure parts.

Frames come from :class:`PatternSource`: 160×120 noise (so JPEG sizes differ from frame to
frame, the case that breaks naive loops) with the frame number written into the top row as
ten black/white 16×16 blocks, so every stored frame can be checked against what was served.

"Byte-identical" here means exactly equal: ``Frame.raw`` is the padded slot the feeder
wrote (JPEG + zero bytes, ``slot_bytes`` long), and ``strip_padding(raw)`` is the served JPEG.
"""

from __future__ import annotations

import io
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from nikon_faults import WorkerFaults
from numpy.typing import NDArray
from PIL import Image

from drivers.camera import CameraSettings, decode_image
from drivers.errors import (
    CameraBusyError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraStorageFullError,
    CameraTimeoutError,
    CameraUnsupportedError,
)
from drivers.nikon import (
    GP_ERRORS,
    CameraWatchdogError,
    CameraWorkerDiedError,
    NikonCamera,
    RetryPolicy,
    WatchdogTimeouts,
    WorkerSession,
    camera_error,
    classify_gp_error,
    detect_cameras,
    nearest_choice,
    parse_f_number,
    parse_iso,
    parse_shutter_s,
    shutter_s_from_raw,
)
from labctl.clock import VirtualClock
from simulators.vcamera import (
    CAPTURES_PER_SESSION,
    FRAME_NAME,
    VCAMERA_MODEL,
    FrameTooLargeError,
    VirtualCameraFeeder,
    libgphoto2_version,
    pad_jpeg,
    port_driver_dir,
    strip_padding,
    vcamera_unavailable_reason,
)

VCAM_REASON = vcamera_unavailable_reason()
needs_vcam = pytest.mark.environment(VCAM_REASON)  # skipped without it (failed in CI)

VCAM_SHUTTER_CHOICES = [
    "1.0000s",
    "0.1000s",
    "0.0500s",
    "0.0200s",
    "0.0100s",
    "0.0050s",
    "0.0025s",
    "0.0012s",
    "0.0001s",
]
MARKER_BITS = 10
BLOCK = 16


def encode_jpeg(pixels: NDArray[np.uint8], quality: int = 85) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, "JPEG", quality=quality)
    return buffer.getvalue()


def read_marker(pixels: NDArray[np.uint8]) -> int:
    """The frame number written by :class:`PatternSource`."""
    bits = [pixels[0:BLOCK, BLOCK * i : BLOCK * (i + 1)].mean() > 127 for i in range(MARKER_BITS)]
    return sum(1 << i for i, bit in enumerate(bits) if bit)


class PatternSource:
    """Frame source: numbered noise frames; optionally advances a clock and corrupts frames."""

    def __init__(self, clock: VirtualClock | None = None, step_s: float = 10.0) -> None:
        self.rng = np.random.default_rng(7)
        self.count = 0
        self.clock = clock
        self.step_s = step_s
        self.corrupt_next = 0

    def __call__(self) -> bytes:
        self.count += 1
        if self.clock is not None:
            self.clock.advance_s(self.step_s)
        pixels = self.rng.integers(0, 256, (120, 160), dtype=np.uint8)
        for i in range(MARKER_BITS):
            pixels[0:BLOCK, BLOCK * i : BLOCK * (i + 1)] = 255 if (self.count >> i) & 1 else 0
        jpeg = encode_jpeg(pixels)
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            # SOI and EOI in place (the feeder accepts it), no decodable image in between
            jpeg = (
                b"\xff\xd8" + self.rng.bytes(len(jpeg) - 4).replace(b"\xff", b"\x00") + b"\xff\xd9"
            )
        return jpeg


@pytest.fixture(autouse=True)
def no_leftovers() -> Iterator[None]:
    """Fail a test that leaves worker processes or threads behind."""
    threads_before = set(threading.enumerate())
    yield
    assert multiprocessing.active_children() == []
    assert set(threading.enumerate()) <= threads_before


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture
def faults() -> WorkerFaults:
    return WorkerFaults()


@pytest.fixture
def source(clock: VirtualClock) -> PatternSource:
    return PatternSource(clock)


@pytest.fixture
def feeder(tmp_path: Path, source: PatternSource) -> VirtualCameraFeeder:
    return VirtualCameraFeeder(tmp_path / "feed", source)


@pytest.fixture
def make_camera(
    feeder: VirtualCameraFeeder, clock: VirtualClock
) -> Iterator[Callable[..., NikonCamera]]:
    cameras: list[NikonCamera] = []

    def make(**overrides: Any) -> NikonCamera:
        options: dict[str, Any] = {
            "accept_models": (VCAMERA_MODEL,),
            "environment": feeder.environment(),
            "hooks": feeder,
            "session_capture_limit": CAPTURES_PER_SESSION,
            "optional_settings": frozenset({"iso", "image_quality"}),
            "clock": clock,
        }
        options.update(overrides)
        camera = NikonCamera(**options)
        cameras.append(camera)
        return camera

    yield make
    for camera in cameras:
        camera.close()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def assert_served(frame_raw: bytes, feeder: VirtualCameraFeeder) -> int:
    """The frame is exactly the latest served slot; returns its sequence number."""
    seq = feeder.identify(frame_raw)
    assert seq == feeder.last_seq
    assert frame_raw == feeder.slot_image(seq)
    assert len(frame_raw) == feeder.slot_bytes
    assert strip_padding(frame_raw) == feeder.served(seq)
    return seq


# --- error mapping ---------------------------------------------------------------------

EXPECTED_MAPPING = [
    (-110, "capture", CameraBusyError),
    (-10, "capture", CameraTimeoutError),
    (-7, "capture", CameraDisconnectedError),
    (-34, "capture", CameraDisconnectedError),
    (-35, "capture", CameraDisconnectedError),
    (-37, "capture", CameraDisconnectedError),
    (-51, "capture", CameraDisconnectedError),
    (-52, "capture", CameraDisconnectedError),
    (-105, "open", CameraDisconnectedError),
    (-53, "open", CameraDisconnectedError),
    (-60, "open", CameraDisconnectedError),
    (-1, "capture", CameraError),
    (-1, "config", CameraConfigError),
    (-3, "capture", CameraStorageFullError),
    (-115, "capture", CameraStorageFullError),
    (-113, "capture", CameraError),
    (-2, "config", CameraConfigError),
    (-6, "capture", CameraUnsupportedError),
    (-108, "capture", CameraError),
    (-107, "capture", CameraError),
    (-112, "capture", CameraError),
    (-4, "open", CameraError),
    (-5, "open", CameraError),
    (-31, "open", CameraError),
    (-102, "capture", CameraError),
    (-999, "capture", CameraError),
]


@pytest.mark.parametrize(("code", "context", "expected"), EXPECTED_MAPPING)
def test_error_codes_map_to_the_spec_table(code: int, context: Any, expected: type) -> None:
    error = camera_error(code, "message from the library", context=context)
    assert type(error) is expected
    assert error.code == code
    assert str(code) in str(error) and "message from the library" in str(error)


def test_error_classes_and_hints() -> None:
    assert classify_gp_error(-110) == "transient"
    assert classify_gp_error(-1) == "ambiguous"
    assert classify_gp_error(-3) == "storage"
    assert classify_gp_error(-999) == "unknown"
    assert "gvfs" in str(camera_error(-53, "Could not claim the USB device", context="open"))
    assert "IOLIBS" in str(camera_error(-5, "Unknown port", context="open"))
    assert len(GP_ERRORS) == 24


@needs_vcam
def test_error_table_names_match_libgphoto2_constants() -> None:
    libgphoto2_version()  # imports gphoto2 without leaving IOLIBS changed
    import gphoto2 as gp

    for code, (name, _kind) in GP_ERRORS.items():
        assert getattr(gp, name) == code, name


# --- choice parsing and matching ---------------------------------------------------------


def test_choice_parsers() -> None:
    assert parse_shutter_s("0.0200s") == pytest.approx(0.02)
    assert parse_shutter_s("1/250") == pytest.approx(0.004)
    assert parse_shutter_s("1 1/3") == pytest.approx(4 / 3)
    assert parse_shutter_s("30") == 30.0
    assert parse_shutter_s("Bulb") is None and parse_shutter_s("Time") is None
    assert parse_f_number("f/5.6") == 5.6 and parse_f_number("f/22") == 22.0
    assert parse_f_number("") is None
    assert parse_iso("400") == 400.0 and parse_iso("Auto") is None and parse_iso("Hi 1") is None
    assert shutter_s_from_raw(100) == 0.01
    assert shutter_s_from_raw(0xFFFFFFFF) is None


def test_nearest_choice_is_strict() -> None:
    assert nearest_choice(0.02, VCAM_SHUTTER_CHOICES, parse_shutter_s, what="s") == "0.0200s"
    nikon = ["0.0001s", "0.0002s", "0.2500s", "0.3333s", "0.5000s", "Bulb"]
    assert nearest_choice(1 / 3, nikon, parse_shutter_s, what="s", shutter=True) == "0.3333s"
    # 1/8000 s printed with four decimals: accepted through the absolute tolerance
    assert nearest_choice(1 / 8000, nikon, parse_shutter_s, what="s", shutter=True) == "0.0001s"
    with pytest.raises(CameraConfigError):
        nearest_choice(1 / 8000, nikon, parse_shutter_s, what="s", shutter=False)
    with pytest.raises(CameraConfigError, match=r"0\.03 is not offered.*0\.0200s"):
        nearest_choice(0.03, VCAM_SHUTTER_CHOICES, parse_shutter_s, what="s", shutter=True)
    assert nearest_choice(8.0, ["f/5.6", "f/8", "f/11"], parse_f_number, what="f") == "f/8"
    with pytest.raises(CameraConfigError, match=r"allowed: f/5\.6, f/8"):
        nearest_choice(7.1, ["f/5.6", "f/8"], parse_f_number, what="f")


@given(st.sampled_from([10000, 1000, 500, 200, 100, 50, 25, 12, 1]))
def test_every_raw_shutter_value_finds_its_own_choice(raw: int) -> None:
    shutter_s = shutter_s_from_raw(raw)
    assert shutter_s is not None
    choice = nearest_choice(shutter_s, VCAM_SHUTTER_CHOICES, parse_shutter_s, what="s")
    assert choice == f"{raw / 10000:.4f}s"


# --- the feeder ---------------------------------------------------------------------------


def test_feeder_pads_to_one_fixed_slot(tmp_path: Path) -> None:
    source = PatternSource()
    feeder = VirtualCameraFeeder(tmp_path / "feed", source, slot_bytes=32 * 1024)
    assert feeder.last_seq == 0  # the blank primer
    sizes = set()
    for k in range(1, 6):
        feeder.before_capture()
        assert feeder.last_seq == k
        on_disk = feeder.frame_path.read_bytes()
        assert len(on_disk) == 32 * 1024
        assert on_disk == feeder.slot_image(k)
        assert strip_padding(on_disk) == feeder.served(k)
        assert feeder.identify(on_disk) == k and feeder.identify(feeder.served(k)) == k
        sizes.add(len(feeder.served(k)))
        assert read_marker(decode_image(on_disk)) == k
    assert len(sizes) > 1  # the JPEGs really differ in size
    assert sorted(p.name for p in feeder.camera_dir.iterdir()) == [FRAME_NAME]
    assert feeder.identify(b"\xff\xd8 not served \xff\xd9") is None
    env = feeder.environment()
    assert env["VCAMERADIR"] == str(feeder.camera_dir)
    assert env["IOLIBS"] == str(port_driver_dir("vusb"))
    assert env["XDG_CONFIG_HOME"] == str(feeder.config_dir)


def test_feeder_refuses_bad_frames_and_foreign_files(tmp_path: Path) -> None:
    feeder = VirtualCameraFeeder(tmp_path / "feed", PatternSource(), slot_bytes=2048)
    big = encode_jpeg(np.random.default_rng(1).integers(0, 256, (64, 64), dtype=np.uint8))
    with pytest.raises(FrameTooLargeError, match=rf"{len(big)} bytes does not fit the 2048"):
        feeder.publish(big)
    with pytest.raises(ValueError, match="not a complete JPEG"):
        feeder.publish(b"PNG?")
    assert feeder.last_seq == 0  # nothing was published
    with pytest.raises(FrameTooLargeError):
        pad_jpeg(big, 1024)
    (feeder.camera_dir / "other.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"must hold only frame\.jpg"):
        feeder.before_session()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="must be empty"):
        VirtualCameraFeeder(tmp_path / "busy", PatternSource())


def test_feeder_history_and_undersized_fault(tmp_path: Path) -> None:
    feeder = VirtualCameraFeeder(tmp_path / "feed", PatternSource(), history=3)
    for _ in range(5):
        feeder.before_capture()
    with pytest.raises(KeyError, match="fell out of the last 3"):
        feeder.served(2)
    assert feeder.served(5) and feeder.identify(feeder.slot_image(3)) == 3
    feeder.inject_undersized(1)
    feeder.before_capture()
    assert feeder.frame_path.stat().st_size == len(feeder.served(6)) < feeder.slot_bytes
    feeder.before_session()  # a new camera must see the full slot size
    assert feeder.frame_path.read_bytes() == feeder.slot_image(6)


# --- the backend on the virtual camera ------------------------------------------------------


@needs_vcam
def test_detect_and_model_selection(
    feeder: VirtualCameraFeeder, clock: VirtualClock, make_camera: Callable[..., NikonCamera]
) -> None:
    assert detect_cameras(feeder.environment()) == [(VCAMERA_MODEL, "usb:001,001")]
    retry = RetryPolicy(reconnect_backoff_s=(1.0, 2.0, 4.0), connect_timeout_s=10.0)
    camera = make_camera(accept_models=("Nikon DSC D7100",), retry=retry)
    with pytest.raises(CameraDisconnectedError, match="'Nikon DSC D750' at usb:001,001") as info:
        camera.connect()
    assert info.value.code == -105
    assert "accept_models" in str(info.value)
    # attempts at t = 0, 1, 3, 7 s; the next wait (4 s) would pass the 10 s budget
    assert camera.stats.open_failures == 4
    assert clock.now_s() == 7.0
    assert camera.stats.workers_started == 1


@needs_vcam
def test_no_camera_with_the_real_port_drivers(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera]
) -> None:
    environment = feeder.environment() | {"IOLIBS": str(port_driver_dir("iolibs"))}
    camera = make_camera(environment=environment, retry=RetryPolicy(connect_timeout_s=0.0))
    with pytest.raises(CameraDisconnectedError, match="found no camera") as info:
        camera.connect()
    assert info.value.code == -105


@needs_vcam
def test_open_identity_close_and_reopen(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera]
) -> None:
    camera = make_camera()
    with camera:
        identity = camera.identity()
        pid = camera.worker_pid
        assert pid is not None and pid_alive(pid) and pid != os.getpid()
        assert camera.connected
    assert (identity.backend, identity.model, identity.port) == (
        "gphoto2",
        VCAMERA_MODEL,
        "usb:001,001",
    )
    assert (identity.serial, identity.firmware, identity.lens) == ("0.1", "2.5.11", "")
    assert identity.extra["manufacturer"] == "GP"
    # The library's own version, whichever is installed, above the virtual camera's floor.
    reported = tuple(int(part) for part in identity.extra["libgphoto2"].split("."))
    assert reported == libgphoto2_version() and reported > (2, 5, 30)
    assert camera.worker_pid is None and not camera.connected and not pid_alive(pid)
    camera.close()  # idempotent
    # host-side settings went to the feeder's folder, not the user's
    settings_file = feeder.config_dir / "gphoto" / "settings"
    assert sorted(settings_file.read_text().split()) == [
        "ptp2=autofocus=off",
        "ptp2=capturetarget=sdram",
    ]
    camera.connect()  # a closed camera can be opened again: a new worker, a new gp.Camera
    assert camera.worker_pid not in (None, pid)
    assert camera.identity() == identity
    assert camera.stats.sessions_opened == 2 and camera.stats.workers_started == 2


@needs_vcam
def test_keep_awake_reads_the_battery_level_in_the_session(
    make_camera: Callable[..., NikonCamera],
) -> None:
    camera = make_camera()
    assert camera.keep_awake() == "batterylevel 50%"  # opens the session if needed
    pid = camera.worker_pid
    assert camera.keep_awake() == "batterylevel 50%"
    assert camera.stats.keep_awake_reads == 2
    assert camera.worker_pid == pid and camera.stats.sessions_opened == 1  # the same session
    frame = camera.capture()
    assert frame.raw[:2] == b"\xff\xd8"


@needs_vcam
def test_configure_round_trip(make_camera: Callable[..., NikonCamera]) -> None:
    camera = make_camera()
    assert camera.settings() == CameraSettings(
        iso=None, shutter_s=0.01, f_number=2.8, image_quality=None, capture_target="Internal RAM"
    )
    assert camera.missing_settings == ("image_quality",)
    assert "0.0200s" in camera.allowed("shutter_s") and len(camera.allowed("f_number")) == 18
    assert camera.allowed("iso") == ()
    got = camera.configure(CameraSettings(shutter_s=0.02, f_number=8.0, iso=200))
    assert (got.shutter_s, got.f_number, got.iso) == (0.02, 8.0, None)
    assert sorted(camera.missing_settings) == ["image_quality", "iso"]
    assert camera.settings() == got
    with pytest.raises(CameraConfigError, match=r"0\.03 is not offered.*allowed: 1\.0000s"):
        camera.configure(CameraSettings(shutter_s=0.03, f_number=11.0))
    assert camera.settings().f_number == 8.0  # validation failed before anything was sent
    with pytest.raises(CameraConfigError, match="'Memory stick' is not offered"):
        camera.configure(CameraSettings(capture_target="Memory stick"))
    assert camera.configure(CameraSettings(shutter_s=1 / 50)).shutter_s == 0.02


@needs_vcam
def test_out_of_list_value_is_read_through_the_raw_widget(
    make_camera: Callable[..., NikonCamera],
) -> None:
    camera = make_camera()
    camera.connect()
    pid = camera.worker_pid
    # f/7.5 is not among the vcam's choices; reading 'f-number' now would segfault
    camera._config_call("set_widget", name="5007", value="750")
    assert camera.settings().f_number == 7.5
    assert camera.worker_pid == pid and camera.stats.worker_deaths == 0
    assert camera.configure(CameraSettings(f_number=8.0)).f_number == 8.0


@needs_vcam
def test_a_body_without_a_required_setting_is_refused(
    make_camera: Callable[..., NikonCamera],
) -> None:
    camera = make_camera(optional_settings=frozenset())
    with pytest.raises(CameraUnsupportedError, match="no 'imagequality' setting"):
        camera.connect()
    assert not camera.connected


@needs_vcam
def test_fifty_frames_byte_identical_across_sessions(
    feeder: VirtualCameraFeeder,
    clock: VirtualClock,
    make_camera: Callable[..., NikonCamera],
) -> None:
    camera = make_camera()
    camera.configure(CameraSettings(shutter_s=0.02))
    sizes = set()
    for k in range(1, 51):
        frame = camera.capture()
        seq = assert_served(frame.raw, feeder)
        assert seq == k and frame.seq == k - 1
        assert read_marker(frame.pixels) == k
        assert np.array_equal(frame.pixels, decode_image(feeder.served(seq)))
        assert frame.time_s == 10.0 * k  # the clock at the trigger, after publishing
        assert frame.exposure_s == 0.02
        assert frame.metadata["attempts"] == 1 and frame.metadata["warnings"] == ()
        sizes.add(len(feeder.served(seq)))
    assert len(sizes) > 20
    stats = camera.stats
    assert (stats.frames, stats.capture_requests, stats.sessions_opened) == (50, 50, 2)
    assert stats.error_retries == stats.corrupt_retries == stats.workers_started - 1 == 0
    assert camera.settings().shutter_s == 0.02  # re-applied on the recycled session
    kinds = [event.kind for event in camera.pop_events()]
    assert kinds.count("session_recycled") == 1 and kinds.count("session_opened") == 2


@needs_vcam
def test_storage_budget_without_session_limit(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera]
) -> None:
    camera = make_camera(session_capture_limit=None)
    for _ in range(26):
        assert_served(camera.capture().raw, feeder)
    with pytest.raises(CameraStorageFullError) as info:
        camera.capture()
    assert info.value.code == -3
    # the vcam now answers -1; the backend retries, then recycles the session
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    assert frame.metadata["attempts"] == 3
    assert camera.stats.error_retries == 2 and camera.stats.sessions_opened == 2


@needs_vcam
def test_undersized_frames_are_retried_then_reported(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera]
) -> None:
    camera = make_camera()
    camera.connect()
    feeder.inject_undersized(1)
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    assert frame.metadata["attempts"] == 2 and camera.stats.sessions_opened == 1
    assert "-1" in frame.metadata["warnings"][0]

    feeder.inject_undersized(2)
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    assert frame.metadata["attempts"] == 3 and camera.stats.sessions_opened == 2

    feeder.inject_undersized(3)
    with pytest.raises(CameraError) as info:
        camera.capture()
    assert info.value.code == -1 and type(info.value) is CameraError
    assert_served(camera.capture().raw, feeder)
    assert camera.stats.error_retries == 1 + 2 + 2 and camera.stats.frames == 3


@needs_vcam
def test_corrupt_download_is_retried(
    feeder: VirtualCameraFeeder, source: PatternSource, make_camera: Callable[..., NikonCamera]
) -> None:
    camera = make_camera()
    source.corrupt_next = 1
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    assert read_marker(frame.pixels) == source.count == 2
    assert camera.stats.corrupt_retries == 1
    source.corrupt_next = 3
    with pytest.raises(CameraError, match="still corrupt after 3 attempts") as info:
        camera.capture()
    assert info.value.code == -102


@needs_vcam
def test_preview_is_unsupported_on_the_virtual_camera(
    make_camera: Callable[..., NikonCamera],
) -> None:
    camera = make_camera()
    with pytest.raises(CameraUnsupportedError) as info:
        camera.preview()
    assert info.value.code == -6
    assert camera.connected


@needs_vcam
def test_watchdog_kills_a_hung_call_and_the_next_capture_reconnects(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera], faults: WorkerFaults
) -> None:
    camera = make_camera(timeouts=WatchdogTimeouts(capture_margin_s=1.0), worker_factory=faults)
    camera.configure(CameraSettings(shutter_s=0.02))
    assert_served(camera.capture().raw, feeder)
    old_pid = camera.worker_pid
    assert old_pid is not None
    faults.inject("capture", "hang", 60.0)
    started = time.perf_counter()
    with pytest.raises(CameraTimeoutError, match=r"did not return within 1\.02 s") as info:
        camera.capture()
    elapsed_s = time.perf_counter() - started
    assert isinstance(info.value, CameraWatchdogError)
    assert 1.0 <= elapsed_s < 3.0
    assert not pid_alive(old_pid) and camera.worker_pid is None and not camera.connected
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    assert camera.worker_pid not in (None, old_pid)
    assert camera.settings().shutter_s == 0.02  # re-applied in the new worker's session
    stats = camera.stats
    assert (stats.watchdog_kills, stats.workers_started, stats.sessions_opened) == (1, 2, 2)
    assert "watchdog" in [event.kind for event in camera.pop_events()]


@needs_vcam
def test_a_crashing_worker_is_replaced(
    feeder: VirtualCameraFeeder, make_camera: Callable[..., NikonCamera], faults: WorkerFaults
) -> None:
    camera = make_camera(worker_factory=faults)
    faults.inject("capture", "crash")
    with pytest.raises(CameraDisconnectedError, match="SIGSEGV") as info:
        camera.capture()
    assert isinstance(info.value, CameraWorkerDiedError)
    assert_served(camera.capture().raw, feeder)
    assert camera.stats.worker_deaths == 1 and camera.stats.workers_started == 2


@needs_vcam
def test_old_worker_is_restarted_between_captures(
    feeder: VirtualCameraFeeder, clock: VirtualClock, make_camera: Callable[..., NikonCamera]
) -> None:
    camera = make_camera(worker_max_age_s=3600.0)
    camera.capture()
    first_pid = camera.worker_pid
    clock.advance_s(3600.0)
    assert_served(camera.capture().raw, feeder)
    assert camera.worker_pid != first_pid and camera.stats.workers_started == 2
    assert first_pid is not None and not pid_alive(first_pid)


@needs_vcam
def test_library_errors_are_retried_on_the_clock_or_reconnected(
    feeder: VirtualCameraFeeder,
    clock: VirtualClock,
    make_camera: Callable[..., NikonCamera],
    faults: WorkerFaults,
) -> None:
    camera = make_camera(worker_factory=faults)
    camera.connect()
    faults.inject("capture", "error", code=-110, count=2)
    start_s = clock.now_s()
    frame = camera.capture()
    assert_served(frame.raw, feeder)
    # three publications (10 s of clock each) and back-offs of 0.5 s and 1 s, all clock time
    assert frame.time_s == start_s + 30.0 + 1.5
    assert frame.metadata["attempts"] == 3 and camera.stats.busy_retries == 2

    faults.inject("capture", "error", code=-110, count=6)
    with pytest.raises(CameraBusyError) as busy:
        camera.capture()
    assert busy.value.code == -110 and camera.stats.busy_retries == 2 + 5
    assert not camera.connected  # busy for 15.5 s: the next call reconnects
    assert_served(camera.capture().raw, feeder)
    assert camera.stats.sessions_opened == 2

    faults.inject("capture", "error", code=-10)
    assert_served(camera.capture().raw, feeder)
    assert camera.stats.timeout_retries == 1
    faults.inject("capture", "error", code=-10, count=2)
    with pytest.raises(CameraTimeoutError) as timeout:
        camera.capture()
    assert timeout.value.code == -10 and not isinstance(timeout.value, CameraWatchdogError)

    camera.connect()  # reopen the session the timeout dropped, so the faults hit the next one
    faults.inject("open", "error", code=-53, count=2)  # reconnects 3rd session
    faults.inject("capture", "error", code=-52)
    with pytest.raises(CameraDisconnectedError) as gone:
        camera.capture()
    assert gone.value.code == -52 and camera.stats.disconnects == 1
    start_s = clock.now_s()
    frame = camera.capture()  # open fails twice (-53), waits 1 s and 2 s, then succeeds
    assert_served(frame.raw, feeder)
    assert frame.time_s == start_s + 3.0 + 10.0
    assert camera.stats.open_failures == 2 and camera.stats.sessions_opened == 4
    assert camera.stats.workers_started == 1  # library errors never cost the worker


def test_production_workers_serve_only_camera_operations() -> None:
    served = set(WorkerSession(gp=None).handlers())
    assert served == {
        "autodetect",
        "open",
        "close",
        "get_widget",
        "set_widget",
        "capture",
        "preview",
    }
    with pytest.raises(ValueError, match="unknown worker operation 'fault'"):
        WorkerSession(gp=None).handle("fault", {})
    assert not hasattr(NikonCamera, "inject_worker_fault")
