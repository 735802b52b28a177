"""``labctl show --verify``: a bit flipped inside a stored frame is found."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

from labctl.cli import main
from labctl.store import open_run

ROOT = Path(__file__).resolve().parents[1]


def show(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    return main(["show", *argv], out=out), out.getvalue()


def test_verify_passes_on_a_good_file_and_finds_a_flipped_bit(tmp_path: Path) -> None:
    code = main(
        [
            "run",
            str(ROOT / "protocols" / "silica-2.68um.toml"),
            "--out",
            str(tmp_path / "runs"),
            "--set",
            "record.frames=6",
            "--set",
            "record.duration_s=60",
        ],
        out=io.StringIO(),
    )
    assert code == 0
    (good,) = (tmp_path / "runs").glob("*.h5")
    code, text = show(str(good), "--verify")
    assert code == 0 and "verify     ok: 6 frames checked (0 bad)" in text

    with open_run(good) as run:
        frame = run.avalanches[0].frame(3)
    data = bytearray(good.read_bytes())
    at = data.find(frame)
    assert at > 0 and data.find(frame, at + 1) == -1
    data[at + len(frame) // 2] ^= 0x10
    bad = tmp_path / "damaged" / good.name
    bad.parent.mkdir()
    bad.write_bytes(bytes(data))
    shutil.copytree(good.with_suffix(""), bad.with_suffix(""))  # the journal beside it
    code, text = show(str(bad), "--verify")
    assert code == 1
    assert "verify     DAMAGED: 6 frames checked (1 bad)" in text
