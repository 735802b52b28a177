"""``labctl serve``: the JSON API over published run folders, the token, the confinement.

The run folders are written here the way a run publishes them (journal lines through the
journal writer, a progress file, a snapshot image); no HDF5 file exists, which also proves
the server never needs one.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from starlette.testclient import TestClient

from labctl.errors import UserError
from labctl.progress import PROGRESS_NAME, SNAPSHOT_NAME
from labctl.serve import RunIndex, build_app, is_loopback, serve
from labctl.store import JournalWriter

PROTOCOL_TEXT = '[batch]\nname = "silica-2.68um"\n'
NOW = dt.datetime.now(dt.UTC)


def make_run(
    root: Path,
    run_id: str,
    *,
    n_drums: int = 3,
    frames: int = 5,
    closed: str | None = None,
    progress: dict[str, Any] | None = None,
    image: bytes | None = b"\xff\xd8jpeg",
) -> Path:
    side = root / run_id
    side.mkdir(parents=True)
    j = JournalWriter(side / "journal.jsonl", fsync=False)
    j.add({"k": "run", "run_id": run_id, "n_drums": n_drums, "protocol_text": PROTOCOL_TEXT})
    j.add({"k": "avalanche", "av": 1, "theta_start_deg": 15.0, "start_time": NOW.isoformat()})
    for row in range(frames):
        theta = [15.0 - row - 0.1 * d for d in range(n_drums)]
        theta[0] = float("nan") if row == 1 else theta[0]
        j.add({"k": "rec", "av": 1, "row": row, "time_s": 0.2 * 10**row, "theta_deg": theta})
    j.add({"k": "event", "time_s": 1.0, "utc": NOW.isoformat(), "av": 1, "step": "record",
           "message": "something notable"})  # fmt: skip
    if closed is not None:
        j.add({"k": "close", "status": closed, "reason": "why", "end_time": NOW.isoformat()})
    j.commit()
    j.close()
    if progress is not None:
        (side / PROGRESS_NAME).write_text(json.dumps(progress))
    if image is not None:
        (side / SNAPSHOT_NAME).write_bytes(image)
    return side


def live_progress(**over: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "status": "running",
        "frames": 5,
        "frames_total": 400,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "heartbeat_utc": NOW.isoformat(),
        "heartbeat_s": 30.0,
        "eta_utc": (NOW + dt.timedelta(hours=40)).isoformat(),
        "step": "record",
    }
    doc.update(over)
    return doc


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    root = tmp_path / "runs"
    make_run(root, "20260101-000000-live", progress=live_progress())
    make_run(root, "20250101-000000-done", closed="completed", image=None)
    with TestClient(build_app(RunIndex([root]))) as c:
        yield c


def test_runs_list_has_the_documented_fields(client: TestClient) -> None:
    runs = client.get("/api/runs").json()
    assert [r["run_id"] for r in runs] == ["20260101-000000-live", "20250101-000000-done"]
    live, done = runs
    for key in ("run_id", "status", "alive", "frames", "frames_total", "heartbeat_utc", "eta_utc"):
        assert key in live and key in done
    assert live["status"] == "running" and live["alive"] is True
    assert live["frames"] == 5 and live["frames_total"] == 400
    assert live["eta_utc"] is not None and live["batch"] == "silica-2.68um"
    assert done["status"] == "completed" and done["alive"] is False
    assert done["frames"] == 5  # from the journal: the run has no progress file
    assert live["events"][-1]["message"] == "something notable"


def test_run_detail_carries_the_theta_series(client: TestClient) -> None:
    doc = client.get("/api/runs/20260101-000000-live").json()
    (av,) = doc["avalanches"]
    assert av["index"] == 1 and av["theta_start_deg"] == 15.0
    assert av["time_s"] == pytest.approx([0.2 * 10**r for r in range(5)])
    assert len(av["theta_deg"]) == 5 and all(len(row) == 3 for row in av["theta_deg"])
    assert av["theta_deg"][1][0] is None  # NaN travels as null
    assert av["theta_deg"][4][2] == pytest.approx(15.0 - 4 - 0.2)
    assert client.get("/api/runs/nope").status_code == 404


def test_journal_lines_appended_later_are_picked_up(tmp_path: Path) -> None:
    side = make_run(tmp_path, "r1", progress=live_progress())
    index = RunIndex([tmp_path])
    index.scan()
    first = index.summary("r1", series=True)
    assert first is not None and len(first["avalanches"][0]["time_s"]) == 5
    with open(side / "journal.jsonl", "ab") as f:  # a torn line: not taken until whole
        from labctl.store import encode_line

        line = encode_line({"k": "rec", "av": 1, "row": 5, "time_s": 1e5, "theta_deg": [1, 2, 3]})
        f.write(line[:10])
        f.flush()
        torn = index.summary("r1", series=True)
        assert torn is not None and len(torn["avalanches"][0]["time_s"]) == 5
        f.write(line[10:])
    later = index.summary("r1", series=True)
    assert later is not None and later["avalanches"][0]["time_s"][-1] == 1e5
    assert later["journal_bad_lines"] == 0


def test_a_dead_writer_with_an_old_heartbeat_is_stalled(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    old = (NOW - dt.timedelta(seconds=91)).isoformat()
    recent = (NOW - dt.timedelta(seconds=89)).isoformat()
    make_run(tmp_path, "a-dead-old", progress=live_progress(pid=dead.pid, heartbeat_utc=old))
    make_run(tmp_path, "b-dead-recent", progress=live_progress(pid=dead.pid, heartbeat_utc=recent))
    make_run(tmp_path, "c-alive-old", progress=live_progress(heartbeat_utc=old))
    make_run(tmp_path, "d-dead-closed", closed="failed", progress=live_progress(pid=dead.pid))
    got = {r["run_id"]: (r["status"], r["alive"]) for r in RunIndex([tmp_path]).summaries(NOW)}
    assert got == {
        "a-dead-old": ("stalled", False),
        "b-dead-recent": ("running", False),  # within 3 heartbeats of 30 s
        "c-alive-old": ("running", True),  # a slow process is not a dead one
        "d-dead-closed": ("failed", False),
    }


def test_the_image_is_the_overlay_when_one_is_published(tmp_path: Path) -> None:
    side = make_run(tmp_path, "r1", progress=live_progress())
    with TestClient(build_app(RunIndex([tmp_path]))) as c:
        c.get("/api/runs")
        r = c.get("/api/runs/r1/image")
        assert r.status_code == 200 and r.content == b"\xff\xd8jpeg"
        assert r.headers["content-type"] == "image/jpeg"
        (side / "overlay-latest.png").write_bytes(b"\x89PNG overlay")
        r = c.get("/api/runs/r1/image")
        assert r.content == b"\x89PNG overlay" and r.headers["content-type"] == "image/png"
        assert c.get("/api/runs/r1").json()["image_kind"] == "overlay"


def test_the_page_and_its_vendored_plotting_library_are_served(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200 and "static/uPlot.iife.min.js" in page.text
    assert "http" not in page.text.replace("http://www.w3.org", "")  # nothing from a CDN
    lib = client.get("/static/uPlot.iife.min.js")
    assert lib.status_code == 200 and "uPlot" in lib.text
    assert "MIT" in client.get("/static/uPlot-LICENSE.txt").text


def test_nothing_outside_the_served_folders_can_be_fetched(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    make_run(root, "r1", progress=live_progress())
    secret = tmp_path / "secret"
    secret.mkdir()
    (secret / "journal.jsonl").write_bytes((root / "r1" / "journal.jsonl").read_bytes())
    (secret / SNAPSHOT_NAME).write_bytes(b"SECRET")
    (tmp_path / "secret.jpg").write_bytes(b"SECRET")
    os.symlink(secret, root / "linked-run")  # a run folder that is a link out
    side2 = make_run(root, "r2", image=None)
    os.symlink(tmp_path / "secret.jpg", side2 / SNAPSHOT_NAME)  # an image that is a link out
    with TestClient(build_app(RunIndex([root]))) as c:
        assert [r["run_id"] for r in c.get("/api/runs").json()] == ["r2", "r1"]
        assert c.get("/api/runs/linked-run").status_code == 404
        assert c.get("/api/runs/linked-run/image").status_code == 404
        assert c.get("/api/runs/r2/image").status_code == 404
        for path in (
            "/static/../../progress.py",
            "/static/..%2F..%2Fprogress.py",
            "/static/%2e%2e/_runs.py",
            "/api/runs/..%2Fsecret/image",
            "/api/runs/%2e%2e/image",
            "/api/runs/r1%2F..%2F..%2Fsecret/image",
            "/static/index.html/../../../secret.jpg",
        ):
            r = c.get(path)
            assert r.status_code == 404 and b"SECRET" not in r.content, path


def test_the_api_is_read_only(client: TestClient) -> None:
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        assert client.request(method, "/api/runs").status_code == 405
        assert client.request(method, "/api/runs/20260101-000000-live").status_code == 405


def test_with_a_token_requests_without_it_get_401(tmp_path: Path) -> None:
    make_run(tmp_path, "r1", progress=live_progress())
    token = "s3cret-token"
    with TestClient(build_app(RunIndex([tmp_path]), token)) as c:
        for path in ("/", "/api/runs", "/api/runs/r1", "/api/runs/r1/image", "/static/app.js"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, params={"token": "wrong-token"}).status_code == 401, path
            assert c.get(path, params={"token": token}).status_code == 200, path
        bearer = {"Authorization": f"Bearer {token}"}
        assert c.get("/api/runs", headers=bearer).status_code == 200


def test_a_bind_beyond_loopback_needs_a_token(tmp_path: Path) -> None:
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10")
    with pytest.raises(UserError, match="needs --token"):
        serve([tmp_path], "0.0.0.0", 0, None, io.StringIO())
    with pytest.raises(UserError, match="no such folder"):
        serve([tmp_path / "missing"], "127.0.0.1", 0, None, io.StringIO())


def test_serve_cli_refuses_an_open_bind_in_one_line(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "labctl", "serve", str(tmp_path), "--host", "0.0.0.0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--token" in r.stderr


def test_the_watch_notifies_each_stalled_run_once(tmp_path: Path) -> None:
    from labctl.lab import load_lab, shipped_path
    from labctl.serve import StallWatcher

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    old = (NOW - dt.timedelta(hours=1)).isoformat()
    root = tmp_path / "runs"
    make_run(root, "r-stalled", progress=live_progress(pid=dead.pid, heartbeat_utc=old))
    make_run(root, "r-live", progress=live_progress())
    sink = tmp_path / "sent.txt"
    lab = tmp_path / "lab.toml"
    command = json.dumps([sys.executable, "-c",
                          "import os, sys; open(sys.argv[1], 'a').write("
                          "os.environ['LABCTL_RUN_ID'] + ' ' + os.environ['LABCTL_EVENT'] + '\\n')",
                          str(sink)])  # fmt: skip
    lab.write_text(shipped_path("sim").read_text() + f"\n[notify]\ncommand = {command}\n")
    section = load_lab(str(lab)).lab.notify
    assert section is not None
    problems: list[str] = []
    first = StallWatcher(RunIndex([root]), section, problems.append)
    assert first.look() == ["r-stalled"]
    assert first.look() == []
    assert StallWatcher(RunIndex([root]), section, problems.append).look() == []  # a restart
    assert sink.read_text() == "r-stalled stalled\n" and not problems
