"""Drums tracked frame to frame, the stage axis, the camera roll, and θ per drum and frame.

:class:`DrumTracker` is what the engine holds for a run. It finds the drums on the first
frame, keeps each drum's index for the whole run, follows the drums when the stage turns
(prediction from the stage angle and the calibrated axis, confirmed by a local rim fit;
a full re-detection only when a prediction is not confirmed), and reports θ corrected by
the camera roll learned on a flat pile.

Geometry. A drum at stage angle φ sits at p(φ) = c + R(φ) m in image pixels, with c the
stage axis in the image and m the drum's position relative to the axis at φ = 0. A
positive stage angle turns the sample counter-clockwise on screen; in y-down pixel
coordinates R(φ) maps (dx, dy) to (dx cos φ + dy sin φ, −dx sin φ + dy cos φ). The axis is
the least-squares solution for (c, m₁ … m_n) over every confirmed detection at two or
more stage angles (equivalent to solving p₁ = R(φ)(p₀ − c) + c for c); until then a move
is followed by re-detecting and matching the drums with the known rotation and a common,
unknown translation (a consensus over all drum pairs).

Roll. On a flat pile (θ = 0 by definition) the measured image angles are the camera roll.
If the per-drum values are consistent with one number (χ² of their deviations from the
weighted mean against their σ below the 99 % quantile, Wilson–Hilferty approximation)
one global roll is applied, otherwise each drum gets its own.

Angles are degrees, positions pixels of the frame the tracker is fed.

Why this module is long (about 850 lines): :class:`DrumTracker` is one state machine over a
run (drum identities, the stage axis, the roll calibration, re-detection after a move, focus
checks), and each of its steps reads and updates that one state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.camera import Frame
from labctl.estimate.drums import (
    DrumCircle,
    circle_in_frame,
    find_drums,
    refine_circle,
    wall_edge_width,
)
from labctl.estimate.image import check_image
from labctl.estimate.surface import (
    MAX_SIGMA_BLURRED_DEG,
    OK,
    OUT_OF_FRAME,
    POOR_FIT,
    SUSPENSION,
    DrumSpec,
    SurfaceFit,
    measure_surface,
    measure_surfaces,
)
from labctl.quality import Quality

FrameLike = NDArray[Any] | Frame

CALIBRATION_VERSION = 1
#: Significance of the χ² test that decides between one global roll and per-drum rolls.
ROLL_CHI2_P = 0.01
#: Systematic error of one drum's flat-pile angle added to its σ in that test, degrees.
ROLL_SYSTEMATIC_DEG = 0.1
_Z_99 = 2.326347874  # standard normal quantile for p = 0.01 (one-sided)


def rotate_px(dx: float, dy: float, angle_deg: float) -> tuple[float, float]:
    """Turn an image vector by ``angle_deg`` counter-clockwise on screen (y down)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return dx * c + dy * s, -dx * s + dy * c


def chi2_limit(dof: int, p: float = ROLL_CHI2_P) -> float:
    """Upper ``p`` quantile of χ² with ``dof`` degrees of freedom (Wilson–Hilferty).

    Only p = 0.01 is tabulated exactly (z = 2.3263); other values use a rational
    approximation of the normal quantile (Abramowitz & Stegun 26.2.23, |error| < 4.5e-4).
    """
    if dof < 1:
        return math.inf
    if abs(p - 0.01) < 1e-12:
        z = _Z_99
    else:
        t = math.sqrt(-2.0 * math.log(p))
        z = t - (2.515517 + 0.802853 * t + 0.010328 * t * t) / (
            1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t**3
        )
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


@dataclass(frozen=True)
class DrumEstimate:
    """One drum in one frame.

    ``theta_deg`` is the pile angle to gravity (image angle minus the camera roll),
    positive when the surface rises to the right of the image; ``None`` whenever there is
    no usable surface (``suspension``, or too little of the drum in view). ``sigma_deg`` is
    its standard error from the fit residuals (statistical, per frame; the roll's own
    uncertainty is in :class:`RollCalibration`). ``theta_image_deg`` is the angle before
    the roll correction, ``reason`` explains any quality other than ``ok``.
    """

    index: int
    center_px: tuple[float, float]
    radius_px: float
    theta_deg: float | None
    sigma_deg: float | None
    quality: Quality
    theta_image_deg: float | None = None
    reason: str = ""
    offset_px: float | None = None
    """The chord's distance from the centre along its downward normal, px (overlays)."""

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready mapping (``None`` for missing numbers)."""
        return {
            "index": self.index,
            "center_px": [self.center_px[0], self.center_px[1]],
            "radius_px": self.radius_px,
            "theta_deg": self.theta_deg,
            "sigma_deg": self.sigma_deg,
            "quality": self.quality,
        }


@dataclass(frozen=True)
class FrameEstimate:
    """Every tracked drum in one frame, by index; ``redetected`` if a full search ran."""

    drums: tuple[DrumEstimate, ...]
    stage_angle_deg: float | None = None
    redetected: bool = False

    def theta_deg(self) -> NDArray[np.float64]:
        """θ of every drum in index order, NaN where there is none."""
        return np.array(
            [math.nan if d.theta_deg is None else d.theta_deg for d in self.drums],
            dtype=np.float64,
        )

    def sigma_deg(self) -> NDArray[np.float64]:
        """σθ of every drum in index order, NaN where there is none."""
        return np.array(
            [math.nan if d.sigma_deg is None else d.sigma_deg for d in self.drums],
            dtype=np.float64,
        )

    def qualities(self) -> tuple[Quality, ...]:
        """Quality flag of every drum in index order."""
        return tuple(d.quality for d in self.drums)


@dataclass(frozen=True)
class RollCalibration:
    """Camera roll learned on a flat pile.

    ``mode`` is ``"global"`` (one roll for all drums) or ``"per_drum"``. ``offsets_deg``
    maps drum index to the roll subtracted from its image angle; ``sigmas_deg`` to its
    standard error. ``chi2``/``dof`` are the test statistic of the per-drum values against
    their weighted mean, ``chi2_limit`` its 99 % quantile, ``frames`` how many frames were
    averaged.
    """

    mode: str
    global_deg: float
    global_sigma_deg: float
    offsets_deg: Mapping[int, float]
    sigmas_deg: Mapping[int, float]
    chi2: float
    dof: int
    chi2_limit: float
    frames: int = 1

    def offset_for(self, index: int) -> float:
        """Roll to subtract for drum ``index`` (the global roll for a drum not calibrated)."""
        if self.mode == "per_drum":
            return float(self.offsets_deg.get(index, self.global_deg))
        return self.global_deg

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping for the run file."""
        return {
            "mode": self.mode,
            "global_deg": self.global_deg,
            "global_sigma_deg": self.global_sigma_deg,
            "offsets_deg": {str(k): v for k, v in sorted(self.offsets_deg.items())},
            "sigmas_deg": {str(k): v for k, v in sorted(self.sigmas_deg.items())},
            "chi2": self.chi2,
            "dof": self.dof,
            "chi2_limit": self.chi2_limit,
            "frames": self.frames,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RollCalibration:
        """Inverse of :meth:`as_dict`; raises ``ValueError`` naming a bad field."""
        try:
            mode = str(data["mode"])
            if mode not in ("global", "per_drum"):
                raise ValueError(f"roll.mode must be 'global' or 'per_drum', got {mode!r}")
            return cls(
                mode=mode,
                global_deg=float(data["global_deg"]),
                global_sigma_deg=float(data["global_sigma_deg"]),
                offsets_deg={int(k): float(v) for k, v in dict(data["offsets_deg"]).items()},
                sigmas_deg={int(k): float(v) for k, v in dict(data["sigmas_deg"]).items()},
                chi2=float(data["chi2"]),
                dof=int(data["dof"]),
                chi2_limit=float(data["chi2_limit"]),
                frames=int(data.get("frames", 1)),
            )
        except KeyError as exc:
            raise ValueError(f"roll calibration lacks field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"roll calibration: {exc}") from exc


def roll_from_measurements(
    per_frame: Sequence[Mapping[int, tuple[float, float]]], p: float = ROLL_CHI2_P
) -> RollCalibration:
    """Roll calibration from flat-pile image angles: per frame, {index: (θ_deg, σ_deg)}.

    Each drum's frames are averaged with weights 1/σ²; the drums' values are then tested
    against their weighted mean (χ², ``len − 1`` degrees of freedom, each drum's variance
    its σ² plus ``ROLL_SYSTEMATIC_DEG``²). Below the upper
    ``p`` quantile one global roll (the weighted mean) is used, above it each drum's own.
    Raises ``ValueError`` if no drum was measured.
    """
    sums: dict[int, tuple[float, float]] = {}
    for frame in per_frame:
        for idx, (theta, sigma) in frame.items():
            if not (math.isfinite(theta) and math.isfinite(sigma) and sigma > 0):
                continue
            w = 1.0 / (sigma * sigma)
            sw, swx = sums.get(idx, (0.0, 0.0))
            sums[idx] = (sw + w, swx + w * theta)
    if not sums:
        raise ValueError("no drum gave a usable flat-pile angle: cannot calibrate the roll")
    offsets = {i: swx / sw for i, (sw, swx) in sums.items()}
    sigmas = {i: 1.0 / math.sqrt(sw) for i, (sw, _) in sums.items()}
    weights = {i: sw for i, (sw, _) in sums.items()}
    total = sum(weights.values())
    mean = sum(weights[i] * offsets[i] for i in offsets) / total
    # Each drum's own roll also carries a systematic part σθ does not hold (pixel locking
    # of a nearly level edge, the local lens distortion): only differences beyond both
    # make the rolls per drum.
    chi2 = sum(
        (offsets[i] - mean) ** 2 / (sigmas[i] ** 2 + ROLL_SYSTEMATIC_DEG**2) for i in offsets
    )
    dof = len(offsets) - 1
    limit = chi2_limit(dof, p)
    mode = "per_drum" if dof >= 1 and chi2 > limit else "global"
    return RollCalibration(
        mode=mode,
        global_deg=mean,
        global_sigma_deg=1.0 / math.sqrt(total),
        offsets_deg=offsets if mode == "per_drum" else dict.fromkeys(offsets, mean),
        sigmas_deg=sigmas,
        chi2=chi2,
        dof=dof,
        chi2_limit=limit,
        frames=len(per_frame),
    )


@dataclass
class TrackedDrum:
    """A drum the tracker follows: its index, where it is now, and where it was found.

    ``center_px`` is the current centre (``None`` if the drum has left the frame),
    ``stage_angle_deg`` the stage angle of the last confirmed detection, ``confirmed``
    whether the current position was confirmed by a rim fit.
    """

    index: int
    center_px: tuple[float, float] | None
    radius_px: float
    rim_radius_px: float
    stage_angle_deg: float | None
    confirmed: bool = True
    edge_width_px: float = math.nan
    observations: list[tuple[float, float, float]] = field(default_factory=list)
    """(stage_angle_deg, x_px, y_px) of confirmed detections, for the axis fit."""


def _unpack(frame: FrameLike, stage_angle_deg: float | None) -> tuple[NDArray[Any], float | None]:
    if isinstance(frame, Frame):
        angle = stage_angle_deg if stage_angle_deg is not None else frame.stage_angle_deg
        return check_image(frame.pixels), angle
    return check_image(np.asarray(frame)), stage_angle_deg


def solve_axis(
    observations: Mapping[int, Sequence[tuple[float, float, float]]],
) -> tuple[float, float] | None:
    """Stage axis in the image from drum centres seen at several stage angles.

    ``observations`` maps a drum index to (stage_angle_deg, x_px, y_px) tuples. Solves
    p = c + R(φ) m_i in least squares for the axis c and every drum's m_i; ``None`` unless
    some drum was seen at two angles at least 0.2° apart.
    """
    rows: list[NDArray[np.float64]] = []
    rhs: list[float] = []
    idx = [i for i, obs in observations.items() if len(obs) >= 1]
    col = {i: 2 + 2 * k for k, i in enumerate(idx)}
    n_unk = 2 + 2 * len(idx)
    informative = False
    for i in idx:
        obs = observations[i]
        angles = [o[0] for o in obs]
        if max(angles) - min(angles) >= 0.2:
            informative = True
        for phi, x, y in obs:
            a = math.radians(phi)
            c, s = math.cos(a), math.sin(a)
            rx = np.zeros(n_unk)
            ry = np.zeros(n_unk)
            rx[0], ry[1] = 1.0, 1.0
            k = col[i]
            rx[k], rx[k + 1] = c, s
            ry[k], ry[k + 1] = -s, c
            rows += [rx, ry]
            rhs += [x, y]
    if not informative:
        return None
    sol, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return float(sol[0]), float(sol[1])


class DrumTracker:
    """Stateful θ estimation for one camera and one sample (see the module docstring).

    ``radius_px`` is the expected cavity radius at this frame size (``None``: found on the
    first frame, any size); ``max_drums`` caps how many drums are tracked;
    ``window_fraction`` is the central share of the chord that is fitted;
    ``move_tolerance_deg`` the stage change below which the drums are taken not to have
    moved. ``axis_px`` and ``roll`` may be given from an earlier calibration.
    """

    def __init__(
        self,
        *,
        radius_px: float | None = None,
        max_drums: int | None = None,
        window_fraction: float = 0.7,
        move_tolerance_deg: float = 0.02,
        axis_px: tuple[float, float] | None = None,
        roll: RollCalibration | None = None,
    ) -> None:
        if radius_px is not None and not radius_px > 2:
            raise ValueError(f"radius_px must be > 2, got {radius_px}")
        if not 0.1 <= window_fraction <= 1.0:
            raise ValueError(f"window_fraction must be in [0.1, 1], got {window_fraction}")
        self.radius_px = radius_px
        self.max_drums = max_drums
        self.window_fraction = window_fraction
        self.move_tolerance_deg = move_tolerance_deg
        self.axis_px = axis_px
        self.roll = roll
        self.image_shape: tuple[int, int] | None = None
        self._tracks: dict[int, TrackedDrum] = {}
        self._angle: float | None = None

    # ------------------------------------------------------------------ state

    @property
    def drums(self) -> tuple[TrackedDrum, ...]:
        """The tracked drums in index order."""
        return tuple(self._tracks[i] for i in sorted(self._tracks))

    @property
    def stage_angle_deg(self) -> float | None:
        """Stage angle at which the current positions hold."""
        return self._angle

    def roll_for(self, index: int) -> float:
        """Roll subtracted from drum ``index``'s image angle (0 before calibration), deg."""
        return self.roll.offset_for(index) if self.roll is not None else 0.0

    # ------------------------------------------------------------------ detection

    def detect(self, frame: FrameLike, stage_angle_deg: float | None = None) -> FrameEstimate:
        """Full drum search on ``frame``; known drums keep their index, new ones get new ones.

        Returns the measurement of the frame (as :meth:`measure`).
        """
        img, angle = _unpack(frame, stage_angle_deg)
        self._redetect(img, angle)
        return self._measure_all(img, angle, redetected=True)

    def _radius_hint(self) -> float | None:
        if self.radius_px is not None:
            return self.radius_px
        if self._tracks:
            return float(np.median([t.radius_px for t in self._tracks.values()]))
        return None

    def _redetect(self, img: NDArray[Any], angle: float | None) -> None:
        found = find_drums(img, radius_px=self._radius_hint(), max_drums=self.max_drums)
        self.image_shape = (int(img.shape[0]), int(img.shape[1]))
        if not self._tracks:
            for k, d in enumerate(found):
                self._tracks[k] = self._new_track(k, d, angle)
            self._angle = angle
            return
        predicted = self._predict(angle)
        matches = self._match(found, predicted, angle)
        for i, tr in self._tracks.items():
            if i in matches:
                self._confirm(tr, found[matches[i]], angle)
            else:
                p = predicted.get(i)
                tr.center_px = p
                tr.confirmed = False
        used = set(matches.values())
        nxt = max(self._tracks) + 1
        for j, d in enumerate(found):
            if j not in used:
                self._tracks[nxt] = self._new_track(nxt, d, angle)
                nxt += 1
        self._angle = angle
        self._update_axis()

    def _new_track(self, index: int, d: DrumCircle, angle: float | None) -> TrackedDrum:
        tr = TrackedDrum(
            index, d.center_px, d.radius_px, d.rim_radius_px, angle, edge_width_px=d.edge_width_px
        )
        if angle is not None:
            tr.observations.append((angle, *d.center_px))
        return tr

    def _confirm(self, tr: TrackedDrum, d: DrumCircle, angle: float | None) -> None:
        tr.center_px = d.center_px
        tr.radius_px = d.radius_px
        tr.rim_radius_px = d.rim_radius_px
        if math.isfinite(d.edge_width_px):
            tr.edge_width_px = d.edge_width_px
        tr.stage_angle_deg = angle
        tr.confirmed = True
        if angle is not None:
            obs = (angle, *d.center_px)
            if tr.observations and abs(tr.observations[-1][0] - angle) <= self.move_tolerance_deg:
                tr.observations[-1] = obs
            else:
                tr.observations.append(obs)
            if len(tr.observations) > 64:
                del tr.observations[1:-32]

    def _predict(self, angle: float | None) -> dict[int, tuple[float, float] | None]:
        """Where each drum should be at ``angle`` (its last position when unpredictable)."""
        out: dict[int, tuple[float, float] | None] = {}
        for i, tr in self._tracks.items():
            if tr.center_px is None and not tr.observations:
                out[i] = None
            elif (
                self.axis_px is not None
                and angle is not None
                and tr.observations
                and math.isfinite(tr.observations[-1][0])
            ):
                phi0, x0, y0 = tr.observations[-1]
                dx, dy = rotate_px(x0 - self.axis_px[0], y0 - self.axis_px[1], angle - phi0)
                out[i] = (self.axis_px[0] + dx, self.axis_px[1] + dy)
            else:
                out[i] = tr.center_px
        return out

    def _match(
        self,
        found: list[DrumCircle],
        predicted: Mapping[int, tuple[float, float] | None],
        angle: float | None,
    ) -> dict[int, int]:
        """Track index → index into ``found``.

        With an axis the predictions are matched to the nearest detection; without one the
        drums moved by the known rotation plus an unknown common translation, found as the
        translation that most drum pairs agree on.
        """
        if not found:
            return {}
        r = float(np.median([d.radius_px for d in found]))
        tol = max(3.0, 0.25 * r)
        pts = np.array([d.center_px for d in found])
        shift = np.zeros(2)
        rot = 0.0
        if self.axis_px is None and angle is not None and self._angle is not None:
            rot = angle - self._angle
        refs: dict[int, tuple[float, float]] = {}
        for i, p in predicted.items():
            tr = self._tracks[i]
            base = tr.center_px if self.axis_px is None else p
            if base is None:
                continue
            refs[i] = rotate_px(base[0], base[1], rot) if rot else base
        if not refs:
            return {}
        if self.axis_px is None:
            # Consensus translation over every (track, detection) pair.
            cand = [
                (pts[j][0] - q[0], pts[j][1] - q[1]) for q in refs.values() for j in range(len(pts))
            ]
            best_n, best = -1, np.zeros(2)
            for t in cand:
                n = sum(
                    bool(np.min(np.hypot(pts[:, 0] - q[0] - t[0], pts[:, 1] - q[1] - t[1])) < tol)
                    for q in refs.values()
                )
                if n > best_n:
                    best_n, best = n, np.array(t)
            shift = best
        out: dict[int, int] = {}
        taken: set[int] = set()
        order = sorted(refs)
        for i in order:
            q = np.array(refs[i]) + shift
            dist = np.hypot(pts[:, 0] - q[0], pts[:, 1] - q[1])
            for j in np.argsort(dist):
                if dist[j] > tol:
                    break
                if int(j) not in taken:
                    out[i] = int(j)
                    taken.add(int(j))
                    break
        return out

    def _update_axis(self) -> None:
        obs = {i: tr.observations for i, tr in self._tracks.items() if tr.observations}
        axis = solve_axis(obs)
        if axis is not None:
            self.axis_px = axis

    def calibrate_axis(self, frames: Sequence[tuple[FrameLike, float]]) -> tuple[float, float]:
        """Calibrate the stage axis from frames taken at two or more stage angles, px.

        Each (frame, stage_angle_deg) is detected and matched in turn; the axis is the
        least-squares solution over all confirmed detections. Raises ``ValueError`` if the
        angles do not span at least 0.2°.
        """
        for frame, angle in frames:
            img, a = _unpack(frame, angle)
            if not self._tracks:
                self._redetect(img, a)
            else:
                self._follow(img, a)
        self._update_axis()
        if self.axis_px is None:
            raise ValueError("stage axis needs detections at two stage angles ≥ 0.2° apart")
        return self.axis_px

    # ------------------------------------------------------------------ following

    def _moved(self, angle: float | None) -> bool:
        return (
            angle is not None
            and self._angle is not None
            and abs(angle - self._angle) > self.move_tolerance_deg
        )

    def _follow(self, img: NDArray[Any], angle: float | None) -> bool:
        """Move the tracks to ``angle``; returns True if a full re-detection was needed."""
        if self.axis_px is None or angle is None:
            self._redetect(img, angle)
            return True
        predicted = self._predict(angle)
        shape = img.shape
        failed = False
        for i, tr in self._tracks.items():
            p = predicted.get(i)
            if p is None:
                continue
            r_out = tr.rim_radius_px
            visible = (
                p[0] + r_out > 0
                and p[1] + r_out > 0
                and p[0] - r_out < shape[1] - 1
                and p[1] - r_out < shape[0] - 1
            )
            if not visible:
                tr.center_px = p
                tr.confirmed = False
                continue
            d = refine_circle(img, p[0], p[1], r_out, search_px=max(4.0, 0.15 * r_out))
            if (
                d is not None
                and d.coverage >= 0.25
                and (
                    math.hypot(d.center_px[0] - p[0], d.center_px[1] - p[1])
                    <= max(2.0, 0.05 * r_out)
                )
            ):
                self._confirm(tr, d, angle)
            else:
                tr.center_px = p
                tr.confirmed = False
                failed = failed or circle_in_frame(p[0], p[1], tr.radius_px, shape)
        self._angle = angle
        if failed:
            self._redetect(img, angle)
            return True
        self._update_axis()
        return False

    # ------------------------------------------------------------------ measuring

    def measure(self, frame: FrameLike, stage_angle_deg: float | None = None) -> FrameEstimate:
        """θ of every tracked drum in ``frame`` (the stage angle from the frame if not given).

        Finds the drums on the first call; follows them when the stage angle changed by
        more than ``move_tolerance_deg``; re-fits a drum's rim when its fit is poor.
        """
        img, angle = _unpack(frame, stage_angle_deg)
        if self.image_shape is not None and tuple(img.shape[:2]) != self.image_shape:
            raise ValueError(
                f"frame is {img.shape[1]} × {img.shape[0]} px, the tracker was set up on "
                f"{self.image_shape[1]} × {self.image_shape[0]} px"
            )
        redetected = False
        if not self._tracks:
            self._redetect(img, angle)
            redetected = True
        elif self._moved(angle):
            redetected = self._follow(img, angle)
        return self._measure_all(img, angle, redetected=redetected)

    def _measure_all(
        self, img: NDArray[Any], angle: float | None, *, redetected: bool
    ) -> FrameEstimate:
        tracks = [self._tracks[i] for i in sorted(self._tracks)]
        fits = self._surfaces(img, tracks)
        out = [self._measure_one(img, tr, fits.get(tr.index)) for tr in tracks]
        return FrameEstimate(tuple(out), angle, redetected)

    def _measure_one(
        self, img: NDArray[Any], tr: TrackedDrum, fit: SurfaceFit | None
    ) -> DrumEstimate:
        """Drum ``tr`` in this frame from its surface ``fit`` (``None``: not in view)."""
        if tr.center_px is None or fit is None:
            return DrumEstimate(
                tr.index,
                (math.nan, math.nan),
                tr.radius_px,
                None,
                None,
                OUT_OF_FRAME,
                reason="drum not in view",
            )
        imprecise = fit.sigma_deg is not None and fit.sigma_deg > MAX_SIGMA_BLURRED_DEG
        if fit.quality == POOR_FIT and not imprecise:
            # A quality flag trips (not a mere large σ, as of a defocused frame, which no
            # rim can mend): re-fit the rim in place and measure again.
            d = refine_circle(img, *tr.center_px, tr.rim_radius_px)
            if d is not None and d.coverage >= 0.25:
                moved = math.hypot(
                    d.center_px[0] - tr.center_px[0], d.center_px[1] - tr.center_px[1]
                )
                if moved > 0.25:
                    self._confirm(tr, d, self._angle)
                    fit = self._surface(img, tr)
        if fit.quality == SUSPENSION and math.isfinite(fit.edge_width_px):
            # A step too diffuse for the rim's sharpness of the frame the drum was found
            # on: the focus may have drifted since. Measure the rim's sharpness again and,
            # if it changed, judge the drum by it.
            width = wall_edge_width(img, tr.center_px, tr.radius_px, tr.rim_radius_px)
            old = tr.edge_width_px
            if math.isfinite(width) and not (math.isfinite(old) and abs(width - old) <= 0.2 * old):
                tr.edge_width_px = width
                fit = self._surface(img, tr)
        if tr.center_px is None:
            raise AssertionError("unreachable: a measured drum has a centre")
        theta = fit.theta_image_deg
        roll = self.roll_for(tr.index)
        quality = fit.quality
        if not tr.confirmed and quality == OK:
            quality = POOR_FIT
        return DrumEstimate(
            index=tr.index,
            center_px=tr.center_px,
            radius_px=tr.radius_px,
            theta_deg=None if theta is None else theta - roll,
            sigma_deg=fit.sigma_deg,
            quality=quality,
            theta_image_deg=theta,
            reason=fit.reason if quality == fit.quality else "position predicted, not confirmed",
            offset_px=fit.offset_px,
        )

    def _surface(self, img: NDArray[Any], tr: TrackedDrum) -> SurfaceFit:
        assert tr.center_px is not None
        return measure_surface(
            img,
            tr.center_px,
            tr.radius_px,
            rim_radius_px=tr.rim_radius_px,
            rim_edge_width_px=tr.edge_width_px,
            window_fraction=self.window_fraction,
        )

    def _surfaces(self, img: NDArray[Any], tracks: Sequence[TrackedDrum]) -> dict[int, SurfaceFit]:
        """Surface fits of every track with a position, by index, measured together."""
        seen = [tr for tr in tracks if tr.center_px is not None]
        specs = [
            DrumSpec(tr.center_px, tr.radius_px, tr.rim_radius_px, tr.edge_width_px)
            for tr in seen
            if tr.center_px is not None
        ]
        fits = measure_surfaces(img, specs, window_fraction=self.window_fraction)
        return {tr.index: fit for tr, fit in zip(seen, fits, strict=True)}

    # ------------------------------------------------------------------ roll

    def calibrate_roll(
        self, frames: FrameLike | Sequence[FrameLike], stage_angle_deg: float | None = None
    ) -> RollCalibration:
        """Learn the camera roll from frames of the flat pile after sedimentation.

        θ = 0 by definition there, so each drum's image angle is its roll. Several frames
        are averaged. Only drums with quality ``ok`` count. The result is kept and applied
        to every later measurement; it is also returned.
        """
        seq: Sequence[FrameLike]
        seq = [frames] if isinstance(frames, Frame | np.ndarray) else list(frames)
        if not seq:
            raise ValueError("calibrate_roll needs at least one frame")
        per_frame: list[dict[int, tuple[float, float]]] = []
        for fr in seq:
            img, angle = _unpack(fr, stage_angle_deg)
            if not self._tracks:
                self._redetect(img, angle)
            elif self._moved(angle):
                self._follow(img, angle)
            vals: dict[int, tuple[float, float]] = {}
            for index, fit in self._surfaces(img, self.drums).items():
                if fit.quality == OK and fit.theta_image_deg is not None and fit.sigma_deg:
                    vals[index] = (fit.theta_image_deg, fit.sigma_deg)
            per_frame.append(vals)
        self.roll = roll_from_measurements(per_frame)
        return self.roll

    # ------------------------------------------------------------------ export / import

    def export_calibration(self) -> dict[str, Any]:
        """Drum positions, axis and roll as plain numbers, lists and dicts (JSON/HDF5-ready)."""
        return {
            "version": CALIBRATION_VERSION,
            "image_shape_px": list(self.image_shape) if self.image_shape else None,
            "stage_angle_deg": self._angle,
            "window_fraction": self.window_fraction,
            "axis_px": list(self.axis_px) if self.axis_px is not None else None,
            "drums": [
                {
                    "index": tr.index,
                    "center_px": None if tr.center_px is None else list(tr.center_px),
                    "radius_px": tr.radius_px,
                    "rim_radius_px": tr.rim_radius_px,
                    "rim_edge_width_px": None
                    if not math.isfinite(tr.edge_width_px)
                    else tr.edge_width_px,
                    "stage_angle_deg": tr.stage_angle_deg,
                }
                for tr in self.drums
            ],
            "roll": self.roll.as_dict() if self.roll is not None else None,
        }

    @classmethod
    def from_calibration(cls, data: Mapping[str, Any], **kwargs: Any) -> DrumTracker:
        """A tracker set up from :meth:`export_calibration` output (``ValueError`` if bad)."""
        try:
            version = int(data["version"])
            if version != CALIBRATION_VERSION:
                raise ValueError(f"unknown calibration version {version}")
            axis = data.get("axis_px")
            roll = data.get("roll")
            tracker = cls(
                window_fraction=float(data.get("window_fraction", 0.7)),
                axis_px=(float(axis[0]), float(axis[1])) if axis is not None else None,
                roll=RollCalibration.from_dict(roll) if roll is not None else None,
                **kwargs,
            )
            shape = data.get("image_shape_px")
            tracker.image_shape = (int(shape[0]), int(shape[1])) if shape else None
            angle = data.get("stage_angle_deg")
            tracker._angle = None if angle is None else float(angle)
            for d in data["drums"]:
                c = d["center_px"]
                a = d.get("stage_angle_deg")
                tr = TrackedDrum(
                    index=int(d["index"]),
                    center_px=None if c is None else (float(c[0]), float(c[1])),
                    radius_px=float(d["radius_px"]),
                    rim_radius_px=float(d["rim_radius_px"]),
                    stage_angle_deg=None if a is None else float(a),
                    edge_width_px=float(d.get("rim_edge_width_px") or math.nan),
                )
                if tr.center_px is not None and tr.stage_angle_deg is not None:
                    tr.observations.append((tr.stage_angle_deg, *tr.center_px))
                tracker._tracks[tr.index] = tr
        except KeyError as exc:
            raise ValueError(f"calibration lacks field {exc.args[0]!r}") from exc
        except (TypeError, IndexError) as exc:
            raise ValueError(f"calibration is malformed: {exc}") from exc
        return tracker


def estimate_frame(
    image: FrameLike,
    *,
    roll_deg: float = 0.0,
    radius_px: float | None = None,
    window_fraction: float = 0.7,
) -> FrameEstimate:
    """One-shot: find every drum in ``image`` and measure θ (image angle minus ``roll_deg``)."""
    img, angle = _unpack(image, None)
    drums = find_drums(img, radius_px=radius_px)
    specs = [DrumSpec(d.center_px, d.radius_px, d.rim_radius_px, d.edge_width_px) for d in drums]
    fits = measure_surfaces(img, specs, window_fraction=window_fraction)
    out = []
    for k, (d, fit) in enumerate(zip(drums, fits, strict=True)):
        theta = fit.theta_image_deg
        out.append(
            DrumEstimate(
                index=k,
                center_px=d.center_px,
                radius_px=d.radius_px,
                theta_deg=None if theta is None else theta - roll_deg,
                sigma_deg=fit.sigma_deg,
                quality=fit.quality,
                theta_image_deg=theta,
                reason=fit.reason,
                offset_px=fit.offset_px,
            )
        )
    return FrameEstimate(tuple(out), angle, redetected=True)
