"""The quality of one drum's θ estimate in one frame: one enum from the estimator to the run file.

A :class:`Quality` is a string enum (``Quality.OK == "ok"``), so the estimator, the engine
and JSON output use the names, and each member has a fixed integer :attr:`~Quality.code`,
the value stored in run files (an HDF5 enum of uint8). The codes never change: files
written by every labctl version read alike.

This module imports nothing of labctl, so the estimator, the engine and the store can all
use it.
"""

from __future__ import annotations

import enum


class Quality(enum.StrEnum):
    """Per drum and frame quality of a θ estimate (stored code in brackets).

    * ``OK`` (0): θ measured normally.
    * ``SUSPENSION`` (1): grains in suspension hide the free surface; θ is NaN or unreliable.
    * ``OUT_OF_FRAME`` (2): the drum is not wholly inside the image; θ may be NaN.
    * ``POOR_FIT`` (3): the surface fit failed its quality criteria (inliers, residual);
      θ may be present but should not be trusted.
    * ``MISSING`` (4): no estimate for this drum in this frame (no frame, undecodable...).
    """

    OK = "ok"
    SUSPENSION = "suspension"
    OUT_OF_FRAME = "out_of_frame"
    POOR_FIT = "poor_fit"
    MISSING = "missing"

    @property
    def code(self) -> int:
        """The integer stored in run files (0 ok … 4 missing)."""
        return _CODES[self]

    @classmethod
    def from_code(cls, code: int) -> Quality:
        """The member stored as ``code``; ``ValueError`` for an unknown code."""
        for q, c in _CODES.items():
            if c == code:
                return q
        raise ValueError(f"unknown quality code {code!r}; known: {sorted(_CODES.values())}")


_CODES: dict[Quality, int] = {
    Quality.OK: 0,
    Quality.SUSPENSION: 1,
    Quality.OUT_OF_FRAME: 2,
    Quality.POOR_FIT: 3,
    Quality.MISSING: 4,
}

QUALITY_CODES: dict[str, int] = {q.value: q.code for q in Quality}
"""Name → stored code of every quality, in code order (the run file's HDF5 enum)."""
