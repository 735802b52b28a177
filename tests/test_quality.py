"""One quality enum: names for the estimator, engine and JSON; fixed codes for run files."""

from __future__ import annotations

import json

import pytest

from labctl.estimate import OK, OUT_OF_FRAME, POOR_FIT, QUALITIES, SUSPENSION
from labctl.quality import QUALITY_CODES, Quality


def test_stored_codes_never_change() -> None:
    assert QUALITY_CODES == {
        "ok": 0,
        "suspension": 1,
        "out_of_frame": 2,
        "poor_fit": 3,
        "missing": 4,
    }
    for q in Quality:
        assert Quality.from_code(q.code) is q
    with pytest.raises(ValueError, match="unknown quality code 5"):
        Quality.from_code(5)


def test_the_estimator_flags_are_the_enum_and_read_as_their_names() -> None:
    assert all(isinstance(q, Quality) for q in QUALITIES)
    assert (OK, SUSPENSION, OUT_OF_FRAME, POOR_FIT) == (
        Quality.OK,
        Quality.SUSPENSION,
        Quality.OUT_OF_FRAME,
        Quality.POOR_FIT,
    )
    assert json.dumps({"quality": Quality.OUT_OF_FRAME}) == '{"quality": "out_of_frame"}'
    assert f"{Quality.POOR_FIT}" == "poor_fit"
