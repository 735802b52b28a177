"""``labctl run --json`` / ``--log FILE`` and ``--json`` on ``stage info`` / ``camera info``."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from labctl.cli import main

SHORT = ["--set", "record.frames=6", "--set", "record.duration_s=600"]


def run_cli(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def test_run_json_is_one_summary_object_and_the_log_keeps_the_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "run.log"
    code, text = run_cli(
        "run", "silica-2.68um", "--sim", "--out", str(tmp_path), "--json", "--log", str(log), *SHORT
    )
    assert code == 0
    summary = json.loads(text)  # stdout holds the summary and nothing else
    (run_file,) = tmp_path.glob("*.h5")
    assert summary["run_file"] == str(run_file)
    assert summary["status"] == "completed" and summary["exit_code"] == 0
    assert summary["n_frames"] == 6 and summary["avalanches"][0]["n_frames"] == 6
    assert summary["simulated"] is True and summary["journal"]["lines"] > 6
    screen = capsys.readouterr().err  # with --json the operator's lines go to stderr
    kept = log.read_text()
    for line in screen.splitlines():
        assert line in kept
    assert "[1] record" in kept and "frame 6/6" in kept
    assert kept.rstrip().endswith(f"run completed: {run_file}")
    assert "\x1b[" not in kept  # plain lines, never the terminal's redraws


def test_run_log_without_json_copies_stdout_and_errors(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    code, text = run_cli(
        "run", "silica-2.68um", "--sim", "--out", str(tmp_path), "--log", str(log),
        "--set", "sediment.duration_s=1",
    )  # fmt: skip
    # A pile that had no time to settle cannot be zeroed: the run fails, and says so.
    assert code == 1
    kept = log.read_text()
    assert kept.startswith(text)  # everything stdout showed, in order
    assert "labctl run: failed:" in kept  # and the stderr line


def test_run_log_in_a_missing_folder_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "nope" / "run.log"
    code, _ = run_cli("run", "silica-2.68um", "--sim", "--out", str(tmp_path), "--log", str(bad))
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith(f"{bad}: cannot write the log")
    assert not list(tmp_path.glob("*.h5"))


def test_stage_and_camera_info_json() -> None:
    code, text = run_cli("stage", "info", "--sim", "--json")
    assert code == 0
    info = json.loads(text)
    assert info["identity"]["model"].startswith("C-867")
    assert info["soft_limits_deg"][0] < info["soft_limits_deg"][1]
    assert isinstance(info["position_deg"], float) and isinstance(info["referenced"], bool)
    code, text = run_cli("camera", "info", "--sim", "--json")
    assert code == 0
    assert json.loads(text)["identity"]["model"] == "Simulated D7100"
