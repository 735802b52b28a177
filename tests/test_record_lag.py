"""A record whose θ estimation lags logs the lag twice (start, end) with its size, not once
per capture that waited."""

from __future__ import annotations

import time

from test_engine import make

from drivers.camera import Frame
from labctl.engine import DrumReading


def test_a_lag_is_logged_when_it_starts_and_when_it_ends() -> None:
    eng, _loaded, _clock, _stage, _camera, meter, rec, _rep = make(["record.frames=40"])
    measure = meter.measure

    def slow(frame: Frame, stage_angle_deg: float) -> DrumReading:
        time.sleep(0.003)  # captures on the virtual clock are instant: the queue (4) fills
        return measure(frame, stage_angle_deg)

    meter.measure = slow
    eng.run()
    events = [m for kind, m in rec.calls if kind == "event" and "estimation" in m]
    assert len(events) == 2, events
    start, end = events
    assert start.startswith("record: estimation lagging: capture waits (from capture ")
    assert "4 frames queued" in start
    assert end.startswith("record: estimation caught up: ")
    waited = int(end.split("caught up: ")[1].split(" of captures")[0])
    assert 10 <= waited <= 40
    assert len(rec.records) == 40  # every frame still recorded
