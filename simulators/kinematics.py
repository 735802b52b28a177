"""Trapezoidal kinematics of one rotation axis on a clock.

:class:`AxisKinematics` is the single source of truth for where the simulated M-660 is at
any time. The simulated stage (:mod:`simulators.sim_stage`) and the C-867 emulator
(:mod:`simulators.c867`) both drive one; the drum world reads the sample's motion from it
(:meth:`AxisKinematics.segments_between`), so a tilt commanded over the wire turns the piles.

Angles are degrees, speeds degrees per second, accelerations degrees per second², times
seconds on the injected clock. Positions are not wrapped modulo 360.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from labctl.clock import Clock


@dataclass(frozen=True)
class MotionSegment:
    """One move from rest at ``start_deg`` (time ``t0_s``) towards ``target_deg``.

    The profile is trapezoidal (triangular for short moves). ``t_end_s`` is when the axis
    comes to rest; a stop truncates a segment (``stopped_at_s``) and appends a deceleration
    segment.
    """

    t0_s: float
    start_deg: float
    target_deg: float
    speed_deg_s: float
    accel_deg_s2: float
    decel_deg_s2: float
    v0_deg_s: float = 0.0
    """Signed initial velocity (non-zero only for the braking segment after a halt)."""

    @property
    def direction(self) -> float:
        """+1 for increasing angle, −1 for decreasing (sign of the initial velocity if set)."""
        if self.v0_deg_s != 0.0:
            return math.copysign(1.0, self.v0_deg_s)
        return 1.0 if self.target_deg >= self.start_deg else -1.0

    def _profile(self) -> tuple[float, float, float, float]:
        """(v_peak, t_accel, t_cruise, t_decel) of this segment, speeds as magnitudes."""
        d = abs(self.target_deg - self.start_deg)
        v0 = abs(self.v0_deg_s)
        a, dec, vmax = self.accel_deg_s2, self.decel_deg_s2, self.speed_deg_s
        if v0 > 0 and vmax <= v0:
            # Braking segment: decelerate from v0 to rest over exactly d.
            return v0, 0.0, 0.0, v0 / dec
        # Distance needed to reach vmax from v0 and brake back to 0.
        d_ramps = (vmax**2 - v0**2) / (2 * a) + vmax**2 / (2 * dec)
        if d >= d_ramps:
            t_a = (vmax - v0) / a
            t_d = vmax / dec
            return vmax, t_a, (d - d_ramps) / vmax, t_d
        vp = math.sqrt(max((2 * d + v0**2 / a) / (1 / a + 1 / dec), v0**2))
        return vp, (vp - v0) / a, 0.0, vp / dec

    @property
    def duration_s(self) -> float:
        """Time from ``t0_s`` until at rest, s."""
        _, t_a, t_c, t_d = self._profile()
        return t_a + t_c + t_d

    @property
    def t_end_s(self) -> float:
        """Time at which the axis is at rest on ``target_deg``."""
        return self.t0_s + self.duration_s

    def state_at(self, t_s: float) -> tuple[float, float]:
        """(position_deg, signed velocity_deg_s) at time ``t_s``."""
        vp, t_a, t_c, t_d = self._profile()
        v0 = abs(self.v0_deg_s)
        s = self.direction
        tau = t_s - self.t0_s
        if tau <= 0:
            return self.start_deg, s * v0 if v0 else 0.0
        a, dec = self.accel_deg_s2, self.decel_deg_s2
        if tau < t_a:
            x = v0 * tau + 0.5 * a * tau**2
            return self.start_deg + s * x, s * (v0 + a * tau)
        x_a = v0 * t_a + 0.5 * a * t_a**2
        if tau < t_a + t_c:
            return self.start_deg + s * (x_a + vp * (tau - t_a)), s * vp
        x_c = vp * t_c
        td = tau - t_a - t_c
        if td < t_d:
            x = x_a + x_c + vp * td - 0.5 * dec * td**2
            return self.start_deg + s * x, s * (vp - dec * td)
        return self.target_deg, 0.0

    def peak_speed_deg_s(self) -> float:
        """Highest speed reached in this segment, deg/s."""
        return self._profile()[0]


class AxisKinematics:
    """One axis: a history of motion segments on a clock, thread-safe.

    ``start_move`` begins a new segment from the current state (a move commanded while
    moving is replanned from the current position; for simplicity the new segment starts
    from rest at the current position, which is what a C-867 does within one servo cycle
    when a MOV replaces the target at low speed and is conservative for the world).
    ``halt`` brakes at the deceleration, ``stop_abrupt`` stops at once.
    """

    def __init__(
        self,
        clock: Clock,
        position_deg: float = 0.0,
        accel_deg_s2: float = 5000.0,
        decel_deg_s2: float = 5000.0,
    ) -> None:
        self.clock = clock
        self.accel_deg_s2 = accel_deg_s2
        self.decel_deg_s2 = decel_deg_s2
        self._lock = threading.RLock()
        t = clock.now_s()
        self._segments: list[MotionSegment] = [
            MotionSegment(t, position_deg, position_deg, 1.0, accel_deg_s2, decel_deg_s2)
        ]

    def _current(self) -> MotionSegment:
        return self._segments[-1]

    def state_at(self, t_s: float) -> tuple[float, float]:
        """(position_deg, velocity_deg_s) at time ``t_s`` (not before the last segment)."""
        with self._lock:
            for seg in reversed(self._segments):
                if seg.t0_s <= t_s:
                    return seg.state_at(t_s)
            return self._segments[0].start_deg, 0.0

    def position_deg(self) -> float:
        """Position now, degrees."""
        return self.state_at(self.clock.now_s())[0]

    def velocity_deg_s(self) -> float:
        """Signed velocity now, deg/s."""
        return self.state_at(self.clock.now_s())[1]

    def target_deg(self) -> float:
        """Target of the current segment, degrees."""
        with self._lock:
            return self._current().target_deg

    def is_moving(self) -> bool:
        """True until the current segment's end time."""
        with self._lock:
            return self.clock.now_s() < self._current().t_end_s

    def move_end_s(self) -> float:
        """Time at which the current motion ends."""
        with self._lock:
            return self._current().t_end_s

    def start_move(self, target_deg: float, speed_deg_s: float) -> MotionSegment:
        """Begin a move to ``target_deg`` at ``speed_deg_s`` now; returns the new segment."""
        if speed_deg_s <= 0 or not math.isfinite(speed_deg_s):
            raise ValueError(f"speed must be a positive number, got {speed_deg_s}")
        with self._lock:
            t = self.clock.now_s()
            pos, vel = self.state_at(t)
            if vel != 0.0:
                # Replan from the current position: brake is implied; keep it simple and
                # physical by starting the new segment from rest after a stop.
                self._halt_at(t)
                t = self._current().t_end_s
                pos = self._current().target_deg
            seg = MotionSegment(
                t, pos, target_deg, speed_deg_s, self.accel_deg_s2, self.decel_deg_s2
            )
            self._segments.append(seg)
            return seg

    def replay(self, moves: Sequence[tuple[float, float, float, float]]) -> None:
        """Rebuild the history of an axis from ``(t0_s, start_deg, target_deg, speed_deg_s)``
        moves in time order (a simulated rig continuing an interrupted run: the world then
        evolves exactly as it did under the original moves). The axis must not have moved
        yet; every move must start after the axis was created."""
        with self._lock:
            if len(self._segments) != 1:
                raise ValueError("replay needs an axis that has not moved")
            t_last = self._segments[0].t0_s
            for t0, start, target, speed in moves:
                if t0 < t_last:
                    raise ValueError(f"replayed move at {t0} s is before {t_last} s")
                self._segments.append(
                    MotionSegment(t0, start, target, speed, self.accel_deg_s2, self.decel_deg_s2)
                )
                t_last = t0

    def set_position(self, position_deg: float) -> None:
        """Redefine the current position without motion (GCS ``POS`` / referencing)."""
        with self._lock:
            t = self.clock.now_s()
            self._segments.append(
                MotionSegment(
                    t, position_deg, position_deg, 1.0, self.accel_deg_s2, self.decel_deg_s2
                )
            )

    def _halt_at(self, t: float) -> None:
        pos, vel = self.state_at(t)
        if vel == 0.0:
            self._segments.append(
                MotionSegment(t, pos, pos, 1.0, self.accel_deg_s2, self.decel_deg_s2)
            )
            return
        brake = vel**2 / (2 * self.decel_deg_s2)
        stop_at = pos + math.copysign(brake, vel)
        self._segments.append(
            MotionSegment(
                t, pos, stop_at, abs(vel), self.accel_deg_s2, self.decel_deg_s2, v0_deg_s=vel
            )
        )

    def halt(self) -> None:
        """Smooth stop at the deceleration (GCS ``HLT``); target becomes the rest position."""
        with self._lock:
            self._halt_at(self.clock.now_s())

    def stop_abrupt(self) -> None:
        """Immediate stop (GCS ``STP`` / ``#24``): the axis freezes where it is."""
        with self._lock:
            t = self.clock.now_s()
            pos, _ = self.state_at(t)
            self._segments.append(
                MotionSegment(t, pos, pos, 1.0, self.accel_deg_s2, self.decel_deg_s2)
            )

    def segments_between(self, t0_s: float, t1_s: float) -> list[MotionSegment]:
        """Segments whose motion overlaps ``[t0_s, t1_s]`` (for the world's bookkeeping).

        A segment that was cut short by a later one is returned as it was planned; use
        :meth:`state_at` for positions, which honours the cut.
        """
        with self._lock:
            out: list[MotionSegment] = []
            for i, seg in enumerate(self._segments):
                nxt = self._segments[i + 1].t0_s if i + 1 < len(self._segments) else math.inf
                end = min(seg.t_end_s, nxt)
                if seg.t0_s <= t1_s and end >= t0_s and seg.start_deg != seg.target_deg:
                    out.append(seg)
            return out

    def prune_before(self, t_s: float) -> None:
        """Forget segments that ended before ``t_s`` (keeps memory bounded in long runs)."""
        with self._lock:
            keep = [
                s
                for i, s in enumerate(self._segments)
                if i == len(self._segments) - 1 or self._segments[i + 1].t0_s > t_s
            ]
            self._segments = keep
