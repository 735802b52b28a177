"""Camera backend events (reconnects, session recycles …) and counters reach the run file."""

from __future__ import annotations

from drivers.camera import Camera, CameraEvent, CameraIdentity, CameraSettings, Frame
from labctl.clock import VirtualClock
from labctl.engine import EngineOptions
from labctl.engine._camera import CameraPolicy


class _RecyclingCamera(Camera):
    """A camera whose backend reports a session recycle with every capture."""

    def __init__(self) -> None:
        self.captures = 0
        self._events: list[CameraEvent] = []

    def connect(self) -> None:
        self._events.append(CameraEvent(0.0, "session_opened", "sim at usb:001"))

    def close(self) -> None:
        pass

    def identity(self) -> CameraIdentity:
        return CameraIdentity(backend="test", model="test")

    def configure(self, settings: CameraSettings) -> CameraSettings:
        return settings

    def capture(self) -> Frame:
        self.captures += 1
        self._events.append(CameraEvent(1.0, "session_recycled", f"after {self.captures}"))
        return Frame(raw=b"x", time_s=1.0, seq=self.captures - 1, format="jpeg")

    def pop_events(self) -> list[CameraEvent]:
        events, self._events = self._events, []
        return events


def test_backend_events_become_run_events_in_order() -> None:
    logged: list[str] = []
    policy = CameraPolicy(_RecyclingCamera(), VirtualClock(), None, logged.append, EngineOptions())  # type: ignore[arg-type]
    policy.connect(CameraSettings())
    policy.capture()
    policy.capture()
    assert logged == [
        "camera session_opened: sim at usb:001",
        "camera session_recycled: after 1",
        "camera session_recycled: after 2",
    ]


def test_a_backend_without_events_reports_none() -> None:
    class Quiet(_RecyclingCamera):
        def pop_events(self) -> list[CameraEvent]:
            return Camera.pop_events(self)

    assert Quiet().pop_events() == [] and Quiet().counters() == {}
