"""The Nikon backend on the real D7100; runs only with ``LABCTL_NIKON=1`` and the body attached.

Set the body to M (exposure program and release mode are dials on the D7100), switch it on,
connect it by USB and make sure no other program (gvfs, Darktable …) holds it. The tests
change the shutter speed and put it back.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.camera import CameraSettings
from drivers.nikon import (
    D7100_MODEL,
    NikonCamera,
    detect_cameras,
    parse_shutter_s,
)
from labctl.clock import WallClock
from simulators.vcamera import port_driver_dir

pytestmark = pytest.mark.skipif(
    os.environ.get("LABCTL_NIKON") != "1", reason="set LABCTL_NIKON=1 with a D7100 attached"
)


@pytest.fixture(scope="module")
def environment(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Real port drivers; libgphoto2's host-side settings in a temporary folder."""
    config = Path(tmp_path_factory.mktemp("gphoto-config"))
    env = {"XDG_CONFIG_HOME": str(config), "IOLIBS": str(port_driver_dir("iolibs"))}
    detected = detect_cameras(env)
    if not any(model == D7100_MODEL for model, _port in detected):
        pytest.skip(f"no {D7100_MODEL} detected (found {detected or 'nothing'})")
    return env


@pytest.fixture
def camera(environment: dict[str, str]) -> Iterator[NikonCamera]:
    cam = NikonCamera(environment=environment, clock=WallClock())
    with cam:
        yield cam


def test_identity(camera: NikonCamera) -> None:
    identity = camera.identity()
    assert identity.model == D7100_MODEL
    assert identity.serial and identity.firmware
    assert identity.port.startswith("usb:")


def test_shutter_round_trip(camera: NikonCamera) -> None:
    original = camera.settings()
    assert original.capture_target == "Internal RAM" and original.image_quality == "JPEG Fine"
    assert original.shutter_s is not None and original.iso is not None
    times = [t for c in camera.allowed("shutter_s") if (t := parse_shutter_s(c)) is not None]
    target = min(times, key=lambda t: abs(t - 1 / 60))
    try:
        assert camera.configure(CameraSettings(shutter_s=target)).shutter_s == pytest.approx(
            target, rel=0.03, abs=5e-5
        )
    finally:
        camera.configure(CameraSettings(shutter_s=original.shutter_s))
    assert camera.settings().shutter_s == pytest.approx(original.shutter_s, rel=0.03)


def test_twenty_captures_to_internal_ram(camera: NikonCamera) -> None:
    frames = [camera.capture() for _ in range(20)]
    for k, frame in enumerate(frames):
        assert frame.seq == k
        assert frame.raw[:2] == b"\xff\xd8" and len(frame.raw) > 100_000
        assert frame.pixels.ndim == 2 and min(frame.pixels.shape) >= 1000
        assert frame.metadata["t_done_s"] - frame.time_s < 10.0
    times = [frame.time_s for frame in frames]
    assert times == sorted(times)
    assert camera.stats.worker_deaths == camera.stats.watchdog_kills == 0


def test_preview_returns_a_small_jpeg(camera: NikonCamera) -> None:
    frame = camera.preview()
    assert frame.raw[:2] == b"\xff\xd8"
    assert frame.metadata["kind"] == "preview" and frame.pixels.shape[1] >= 320
