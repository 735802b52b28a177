"""The simulated D7100: frames from the world, settings, its capture cycle, falling asleep
when idle, and injected faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.camera import CameraSettings, decode_image
from drivers.errors import (
    CameraBusyError,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraStorageFullError,
    CameraTimeoutError,
)
from labctl.clock import VirtualClock
from simulators.faults import CameraFaults, FaultSchedule, camera_fault_error
from simulators.kinematics import AxisKinematics
from simulators.render import RenderConfig, Renderer
from simulators.sim_camera import D7100_SHUTTER_CHOICES_S, SimCamera, encode_jpeg
from simulators.world import SampleConfig, World


def make_camera(
    seed: int = 0, faults: CameraFaults | None = None, **kwargs: object
) -> tuple[SimCamera, World, AxisKinematics, VirtualClock]:
    clock = VirtualClock()
    axis = AxisKinematics(clock)
    world = World(SampleConfig(), axis, clock, seed=seed)
    renderer = Renderer(world, RenderConfig(scale=0.1))
    cam = SimCamera(renderer, faults=faults, **kwargs)  # type: ignore[arg-type]
    return cam, world, axis, clock


def test_capture_renders_the_world_now_and_takes_the_capture_cycle() -> None:
    cam, world, axis, clock = make_camera(seed=3, capture_cycle_s=0.25)
    seg = axis.start_move(15.0, 90.0)
    clock.advance_s(seg.t_end_s + 30.0)
    with cam:
        t0 = clock.now_s()
        frame = cam.capture()
        assert clock.now_s() == pytest.approx(t0 + 0.25)
        second = cam.capture()
    assert frame.time_s == t0 and frame.seq == 0 and second.seq == 1
    assert frame.raw[:2] == b"\xff\xd8" and frame.format == "jpeg"
    assert frame.pixels.shape == (400, 600) and frame.pixels.dtype == np.uint8
    assert np.array_equal(frame.pixels, decode_image(frame.raw))
    rendered = cam.renderer.render(t0, shutter_s=1 / 125, iso=200, seq=0)
    assert float(np.abs(frame.pixels.astype(np.int16) - rendered).mean()) < 2.0
    assert "theta_true_deg" not in frame.metadata  # the truth's one route: Bench.truth
    assert frame.metadata["phase"] == ("pile",) * 12
    assert frame.stage_angle_deg == pytest.approx(15.0)
    assert frame.exposure_s == pytest.approx(1 / 125) and frame.iso == 200
    # Truth moves with time: the second frame was taken 0.25 s later, the piles relaxed.
    assert not np.array_equal(
        world.true_theta_deg(second.time_s), world.true_theta_deg(frame.time_s)
    )


def test_identity_and_determinism() -> None:
    a, _, _, _ = make_camera(seed=9)
    b, _, _, _ = make_camera(seed=9)
    ident = a.identity()
    assert ident.backend == "sim" and ident.model == "Simulated D7100"
    assert ident.as_dict()["render_scale"] == "0.1"
    with a, b:
        assert a.capture().raw == b.capture().raw


def test_settings_are_validated_read_back_and_change_brightness() -> None:
    cam, _, _, _ = make_camera()
    with cam:
        dim = cam.capture().pixels.astype(np.float64)
        got = cam.configure(CameraSettings(iso=400, shutter_s=1 / 125.3))
        assert got.iso == 400 and got.shutter_s == pytest.approx(1 / 125)
        assert got.shutter_s in D7100_SHUTTER_CHOICES_S
        bright = cam.capture().pixels.astype(np.float64)
        # Background PDMS: 124 DN at the frame centre (less in the vignetted corner) at the
        # reference exposure, twice that at twice the ISO.
        assert 90.0 < float(dim[:10, :10].mean()) < 124.0
        assert float(bright[:10, :10].mean()) / float(dim[:10, :10].mean()) == pytest.approx(
            2.0, rel=0.03
        )
        with pytest.raises(CameraConfigError) as bad_iso:
            cam.configure(CameraSettings(iso=333))
        assert bad_iso.value.code == -2
        with pytest.raises(CameraConfigError):
            cam.configure(CameraSettings(shutter_s=1 / 90))
        with pytest.raises(CameraConfigError):
            cam.configure(CameraSettings(image_quality="NEF (Raw)"))
        assert cam.settings.iso == 400  # a refused change leaves the settings alone


def test_busy_then_retry_succeeds() -> None:
    cam, _, _, _ = make_camera(faults=CameraFaults(busy=FaultSchedule.on(2, 3)))
    with cam:
        assert cam.capture().seq == 0
        for _ in range(2):
            with pytest.raises(CameraBusyError) as err:
                cam.capture()
            assert err.value.code == -110
        assert cam.capture().seq == 1
        assert cam.attempts == 4


def test_disconnect_lasts_until_the_camera_is_back() -> None:
    faults = CameraFaults(disconnect=FaultSchedule.on(2), disconnect_s=3.0)
    cam, _, _, clock = make_camera(faults=faults)
    cam.connect()
    cam.capture()
    with pytest.raises(CameraDisconnectedError) as err:
        cam.capture()
    assert err.value.code == -52 and not cam.connected
    with pytest.raises(CameraDisconnectedError) as again:
        cam.capture()
    assert again.value.code == -52
    with pytest.raises(CameraDisconnectedError) as early:
        cam.connect()
    assert early.value.code == -105
    clock.advance_s(3.0)
    cam.connect()
    assert cam.capture().seq == 1
    cam.close()


def test_hang_blocks_beyond_the_watchdog_on_the_clock() -> None:
    cam, _, _, clock = make_camera(faults=CameraFaults(hang=FaultSchedule.on(1), hang_s=900.0))
    with cam:
        t0 = clock.now_s()
        with pytest.raises(CameraTimeoutError) as err:
            cam.capture()
        assert err.value.code == -10
        assert clock.now_s() - t0 == pytest.approx(900.0)
        assert cam.capture().seq == 0


def test_permanent_failure_survives_reconnects() -> None:
    cam, _, _, _ = make_camera(faults=CameraFaults(broken_from=2))
    with cam:
        cam.capture()
        for _ in range(3):
            with pytest.raises(CameraError) as err:
                cam.capture()
            assert err.value.code == -113
            cam.close()
            cam.connect()


def test_other_capture_faults_and_connect_and_config_faults() -> None:
    faults = CameraFaults(
        error=FaultSchedule.on(1),
        storage_full=FaultSchedule.on(2),
        timeout=FaultSchedule.on(3),
        timeout_s=7.0,
        connect_fail=FaultSchedule.on(1),
        config_reject=FaultSchedule.on(1),
    )
    cam, _, _, clock = make_camera(faults=faults)
    with pytest.raises(CameraDisconnectedError) as no_cam:
        cam.connect()
    assert no_cam.value.code == -105
    cam.connect()
    with pytest.raises(CameraError) as generic:
        cam.capture()
    assert generic.value.code == -1 and type(generic.value) is CameraError
    with pytest.raises(CameraStorageFullError) as full:
        cam.capture()
    assert full.value.code == -3
    t0 = clock.now_s()
    with pytest.raises(CameraTimeoutError):
        cam.capture()
    assert clock.now_s() - t0 == pytest.approx(7.0)
    with pytest.raises(CameraConfigError) as refused:
        cam.configure(CameraSettings(iso=800))
    assert refused.value.code == -1
    assert cam.configure(CameraSettings(iso=800)).iso == 800
    assert cam.capture().seq == 0
    cam.close()
    cam.close()


def test_fault_definitions() -> None:
    assert CameraFaults().capture_fault(1) is None
    f = CameraFaults(hang=FaultSchedule.on(4), busy=FaultSchedule(every=4))
    assert [f.capture_fault(n) for n in (3, 4, 8)] == [None, "hang", "busy"]
    assert isinstance(camera_fault_error("busy", 1), CameraBusyError)
    with pytest.raises(ValueError):
        CameraFaults(hang_s=-1.0)
    with pytest.raises(ValueError):
        camera_fault_error("gremlins", 1)


def test_capture_needs_a_session_and_jpeg_encoder_checks_input() -> None:
    cam, _, _, _ = make_camera()
    with pytest.raises(CameraDisconnectedError):
        cam.capture()
    img = (np.arange(64 * 48) % 256).astype(np.uint8).reshape(48, 64)
    back = decode_image(encode_jpeg(img, quality=95))
    assert back.shape == (48, 64) and float(np.abs(back.astype(int) - img).mean()) < 6.0
    with pytest.raises(ValueError):
        encode_jpeg(np.zeros((4, 4, 3), dtype=np.uint8))
    assert math.isfinite(cam.capture_cycle_s)


def test_a_capture_takes_the_cycle_and_a_trigger_before_the_fetch_is_busy() -> None:
    cam, _, _, clock = make_camera(capture_cycle_s=1.5)
    with cam:
        t0 = clock.now_s()
        cam.trigger()
        assert clock.now_s() == t0  # the shutter fires at once
        with pytest.raises(CameraBusyError, match="not fetched") as busy:
            cam.trigger()
        assert busy.value.code == -110
        frame = cam.fetch()
        assert clock.now_s() == pytest.approx(t0 + 1.5)  # the image is in a cycle later
        assert frame.time_s == t0  # the world's truth of the frame is the one at t0
        with pytest.raises(CameraError, match="nothing was triggered"):
            cam.fetch()
        # Back to back: each capture takes exactly the cycle on the clock, none is refused.
        times = []
        for _ in range(4):
            times.append(cam.capture().time_s)
        assert np.diff(times) == pytest.approx([1.5] * 3)
        assert cam.attempts == 5  # the busy trigger was refused before it counted


def test_an_idle_body_falls_asleep_unless_kept_awake() -> None:
    cam, _, _, clock = make_camera(capture_cycle_s=1.5, auto_off_s=600.0)
    with cam:
        cam.capture()
        for _ in range(10):  # 50 min with a read every 5 min: still awake
            clock.advance_s(300.0)
            assert cam.keep_awake() == "batterylevel 100%"
        cam.capture()
        assert cam.counter.count("keep_awake") == 10
        clock.advance_s(601.0)
        with pytest.raises(CameraDisconnectedError, match="asleep after 601 s idle"):
            cam.capture()
        assert not cam.connected
        cam.connect()  # a new session wakes it
        assert cam.capture().seq == 2
