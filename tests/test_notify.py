"""Notifications: the [notify] command with the notice in its environment, sent once.

The command here is a small Python program that appends its ``LABCTL_*`` environment as one
JSON line to a file, so every test reads back exactly what was sent.
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

import pytest

from labctl.cli import main
from labctl.errors import InvalidFileError
from labctl.lab import load_lab, shipped_path
from labctl.notify import STALL_MARKER, Notice, claim_once, send

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = str(ROOT / "protocols" / "silica-2.68um.toml")
KEYS = ("LABCTL_EVENT", "LABCTL_RUN_ID", "LABCTL_STATUS", "LABCTL_REASON", "LABCTL_RUN_FILE")
WRITER = (
    "import json, os, sys; "
    "open(sys.argv[1], 'a').write(json.dumps({k: v for k, v in os.environ.items() "
    f"if k in {KEYS!r}}}) + '\\n')"
)


def notify_lab(tmp_path: Path, sink: Path, extra: str = "", heartbeat_s: float = 30) -> Path:
    """The shipped sim lab with a heartbeat and a [notify] command writing to ``sink``."""
    text = shipped_path("sim").read_text()
    command = json.dumps([sys.executable, "-c", WRITER, str(sink)])
    text += f"\n[monitor]\nheartbeat_s = {heartbeat_s}\n\n[notify]\ncommand = {command}\n{extra}"
    lab = tmp_path / "lab.toml"
    lab.write_text(text)
    return lab


def sent(sink: Path) -> list[dict[str, Any]]:
    if not sink.exists():
        return []
    return [json.loads(line) for line in sink.read_text().splitlines()]


def test_the_command_gets_the_notice_in_its_environment(tmp_path: Path) -> None:
    sink = tmp_path / "sent.jsonl"
    section = load_lab(str(notify_lab(tmp_path, sink))).lab.notify
    notice = Notice(
        "failed", "run-1", "failed", "StageError during tilt:\n lost", tmp_path / "r.h5"
    )
    assert send(section, notice) == []
    assert sent(sink) == [
        {
            "LABCTL_EVENT": "failed",
            "LABCTL_RUN_ID": "run-1",
            "LABCTL_STATUS": "failed",
            "LABCTL_REASON": "StageError during tilt: lost",
            "LABCTL_RUN_FILE": str(tmp_path / "r.h5"),
        }
    ]


def test_events_not_asked_for_are_not_sent(tmp_path: Path) -> None:
    sink = tmp_path / "sent.jsonl"
    lab = notify_lab(tmp_path, sink, 'events = ["stalled"]\n')
    section = load_lab(str(lab)).lab.notify
    assert send(section, Notice("completed", "r", "completed", "", tmp_path)) == []
    assert sent(sink) == []


def test_a_failing_command_is_reported_not_raised(tmp_path: Path) -> None:
    base = shipped_path("sim").read_text()
    for command, expect in (
        ('["/nonexistent/alert"]', "could not be run"),
        (json.dumps([sys.executable, "-c", "import sys; sys.exit('no route')"]), "exited with 1"),
        (json.dumps([sys.executable, "-c", "import time; time.sleep(5)"]), "did not finish"),
    ):
        lab = tmp_path / "lab.toml"
        lab.write_text(base + f"\n[notify]\ncommand = {command}\ntimeout_s = 0.5\n")
        section = load_lab(str(lab)).lab.notify
        (problem,) = send(section, Notice("failed", "r", "failed", "", tmp_path))
        assert expect in problem


def test_apprise_urls_without_apprise_are_refused_in_one_line(tmp_path: Path) -> None:
    from labctl.notify import apprise_available

    if apprise_available():
        pytest.skip("apprise is installed here")
    lab = tmp_path / "lab.toml"
    lab.write_text(shipped_path("sim").read_text() + '\n[notify]\napprise = ["json://x"]\n')
    with pytest.raises(InvalidFileError, match=r"notify\.apprise: needs the apprise package"):
        load_lab(str(lab))


def test_a_marker_is_claimed_once(tmp_path: Path) -> None:
    assert claim_once(tmp_path) is True
    assert claim_once(tmp_path) is False
    assert (tmp_path / STALL_MARKER).exists()
    assert claim_once(tmp_path / "missing") is False


def test_a_completed_run_is_notified(tmp_path: Path) -> None:
    sink = tmp_path / "sent.jsonl"
    lab = notify_lab(tmp_path, sink)
    out = tmp_path / "runs"
    code = main(
        ["run", PROTOCOL, "--lab", str(lab), "--out", str(out), "--set", "record.frames=5"],
        out=io.StringIO(),
    )
    assert code == 0
    (run_file,) = out.glob("*.h5")
    (notice,) = sent(sink)
    assert notice["LABCTL_EVENT"] == "completed" and notice["LABCTL_STATUS"] == "completed"
    assert notice["LABCTL_RUN_FILE"] == str(run_file)
    assert notice["LABCTL_RUN_ID"] == run_file.stem


def test_a_low_disk_is_notified_once(tmp_path: Path) -> None:
    from labctl.runner import _disk_watch

    sink = tmp_path / "sent.jsonl"
    roomy = load_lab(str(notify_lab(tmp_path, sink, "disk_low_bytes = 0\n"))).lab.notify
    check = _disk_watch(roomy, tmp_path, "r", tmp_path / "r.h5")
    assert check is not None
    check()
    assert sent(sink) == []
    full = load_lab(str(notify_lab(tmp_path, sink, f"disk_low_bytes = {2**62}\n"))).lab.notify
    check = _disk_watch(full, tmp_path, "r", tmp_path / "r.h5")
    assert check is not None
    check()
    check()
    (notice,) = sent(sink)
    assert notice["LABCTL_EVENT"] == "disk_low" and "GB free in" in notice["LABCTL_REASON"]
