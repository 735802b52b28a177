"""Widget choices and raw values: parsing ISO, shutter and f-number choices, matching a
requested number to a choice, and how each :class:`CameraSettings` field maps onto widgets."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

from drivers.errors import (
    CameraConfigError,
)

CHOICE_REL_TOL: Final = 0.03
"""Relative tolerance for matching a requested number to a widget choice.

Neighbouring stops of ISO, shutter speed and f-number differ by at least 10 % (third
stops), so 3 % picks the intended choice and never its neighbour, while absorbing the
rounding of choice strings (``1/3 s`` is shown as ``0.3333s``).
"""

SHUTTER_ABS_TOL_S: Final = 5e-5
"""Absolute tolerance for shutter times: half the last digit of libgphoto2's ``%.4fs``."""

# --- choices and raw values --------------------------------------------------------------


def parse_shutter_s(choice: str) -> float | None:
    """Seconds from a shutter-speed choice (``"0.0200s"``, ``"1/50"``, ``"1 1/3"``, ``"30"``).

    ``None`` for choices that are not a time (``"Bulb"``, ``"Time"``).
    """
    text = choice.strip().removesuffix("s").strip()
    match = re.fullmatch(r"(?:(\d+)\s+)?(\d+)/(\d+)", text)
    if match is not None:
        whole = float(match.group(1) or 0)
        denominator = float(match.group(3))
        if denominator == 0:
            return None
        return whole + float(match.group(2)) / denominator
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0 else None


def parse_f_number(choice: str) -> float | None:
    """The f-number of a choice such as ``"f/5.6"`` (or ``"5.6"``); ``None`` if not a number."""
    text = choice.strip().removeprefix("f/")
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0 else None


def parse_iso(choice: str) -> float | None:
    """The ISO number of a choice such as ``"400"``; ``None`` for ``"Auto"``, ``"Hi 1"`` …."""
    text = choice.strip()
    return float(text) if text.isdigit() and int(text) > 0 else None


def shutter_s_from_raw(raw: int) -> float | None:
    """Seconds from PTP ExposureTime (0x500D, units of 1/10000 s); ``None`` for Bulb/Time."""
    if raw in (0xFFFFFFFF, 0xFFFFFFFD) or raw <= 0:
        return None
    return raw / 10000.0


def f_number_from_raw(raw: int) -> float | None:
    """F-number from PTP FNumber (0x5007, units of 1/100); ``None`` when 0 (no CPU lens)."""
    return raw / 100.0 if raw > 0 else None


def iso_from_raw(raw: int) -> float | None:
    """ISO from PTP ExposureIndex (0x500F); ``None`` when 0."""
    return float(raw) if raw > 0 else None


def matches(requested: float, offered: float, *, shutter: bool) -> bool:
    tol = max(CHOICE_REL_TOL * abs(requested), SHUTTER_ABS_TOL_S if shutter else 0.0)
    return abs(offered - requested) <= tol


def nearest_choice(
    requested: float,
    choices: Sequence[str],
    parse: Callable[[str], float | None],
    *,
    what: str,
    shutter: bool = False,
) -> str:
    """The choice string whose value is nearest ``requested``, if it lies within tolerance.

    Tolerance: :data:`CHOICE_REL_TOL` relative, and for shutter times at least
    :data:`SHUTTER_ABS_TOL_S`. Raises :class:`CameraConfigError` naming the allowed values
    when no choice is close enough (a strict validator: nothing is snapped silently).
    """
    offered = [(value, choice) for choice in choices if (value := parse(choice)) is not None]
    if offered:
        value, choice = min(offered, key=lambda vc: abs(vc[0] - requested))
        if matches(requested, value, shutter=shutter):
            return choice
    allowed = ", ".join(choice for _, choice in offered) or "none"
    raise CameraConfigError(
        f"{what} {requested:g} is not offered by the camera (allowed: {allowed})"
    )


@dataclass(frozen=True)
class Setting:
    """How one :class:`CameraSettings` field maps onto libgphoto2 widgets."""

    field: str
    widget: str
    raw: str | None = None
    parse: Callable[[str], float | None] | None = None
    from_raw: Callable[[int], float | None] | None = None
    shutter: bool = False


SETTINGS: Final[tuple[Setting, ...]] = (
    Setting("capture_target", "capturetarget"),
    Setting("image_quality", "imagequality"),
    Setting("iso", "iso", "500f", parse_iso, iso_from_raw),
    Setting("shutter_s", "shutterspeed", "500d", parse_shutter_s, shutter_s_from_raw, True),
    Setting("f_number", "f-number", "5007", parse_f_number, f_number_from_raw),
)
SETTING_FIELDS: Final = tuple(s.field for s in SETTINGS)
"""The :class:`CameraSettings` fields this backend sets, in the order it sets them."""


def setting_spec(field_name: str) -> Setting:
    for spec in SETTINGS:
        if spec.field == field_name:
            return spec
    raise ValueError(f"unknown camera setting {field_name!r}; known: {', '.join(SETTING_FIELDS)}")


def value_of(spec: Setting, choice: str) -> Any:
    if spec.parse is None:
        return choice
    value = spec.parse(choice)
    return int(value) if value is not None and spec.field == "iso" else value


def same_value(spec: Setting, expected: Any, got: Any) -> bool:
    if spec.parse is None or expected is None or got is None:
        return bool(expected == got)
    return matches(float(expected), float(got), shutter=spec.shutter)
