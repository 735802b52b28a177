"""The live page in a real browser: Debian's Chromium, driven by Playwright.

A simulated run is recorded, ``labctl serve`` serves its folder, and headless Chromium loads
the page: the run is listed, its θ chart exists with one series per drum, the latest frame
is shown; then a frame appended to a live run's journal reaches the chart by the page's own
polling. The screenshot is kept in ``test-artifacts/serve-page.png``.

Chromium comes from Debian (``.ci/run`` installs it); Playwright never downloads a browser.
A machine without ``/usr/bin/chromium`` skips this file; where every test must run
(``LABCTL_REQUIRE_ALL_TESTS``, set by CI) it fails.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright import sync_api as playwright_api

from labctl.store import encode_line

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.environment(
    None if CHROMIUM.exists() else f"no {CHROMIUM} on this machine (Debian's chromium package)"
)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """A completed simulated run in a folder, and the address of ``labctl serve`` on it."""
    out = tmp_path_factory.mktemp("runs")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    subprocess.run(
        [sys.executable, "-m", "labctl", "run", str(ROOT / "protocols" / "silica-2.68um.toml"),
         "--sim", "--out", str(out), "--set", "record.frames=40"],
        check=True, capture_output=True, timeout=120, env=env,
    )  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "serve", str(out), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), url
        yield url, out
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def test_the_page_shows_the_run_and_its_curves(served: tuple[str, Path]) -> None:
    url, out = served
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    with playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(url)
            page.wait_for_selector(".chart canvas", timeout=20_000)
            page.wait_for_function(
                "document.getElementById('frame').naturalWidth > 0", timeout=20_000
            )
            assert run_dir.name in page.inner_text("#runs")
            assert "completed" in page.inner_text("#d-title")
            series = page.evaluate(
                "Object.values(window.labctlPlots)"
                ".map(p => [p.series.length - 1, p.data[0].length])"
            )
            assert series == [[12, 40]]  # one curve per drum, every frame on the log axis
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "serve-page.png"), full_page=True)

            # A live run: a frame appended to its journal reaches the chart by polling.
            live = out / "20991231-235959-live"
            live.mkdir()
            header = json.loads((run_dir / "journal.jsonl").read_text().splitlines()[0])
            header = {k: v for k, v in header.items() if k != "crc"} | {"run_id": live.name}
            lines = [header, {"k": "avalanche", "av": 1, "theta_start_deg": 15.0}]
            lines += [
                {"k": "rec", "av": 1, "row": i, "time_s": 0.2 * 3**i, "theta_deg": [15.0 - i] * 12}
                for i in range(3)
            ]
            journal = live / "journal.jsonl"
            journal.write_bytes(b"".join(encode_line(x) for x in lines))
            page.wait_for_function(
                "document.querySelector('#d-title').textContent.includes('20991231')",
                timeout=20_000,
            )
            page.wait_for_function(
                "Object.values(window.labctlPlots).some(p => p.data[0].length === 3)",
                timeout=20_000,
            )
            row = {"k": "rec", "av": 1, "row": 3, "time_s": 100.0, "theta_deg": [11.0] * 12}
            with journal.open("ab") as f:
                f.write(encode_line(row))
            page.wait_for_function(
                "Object.values(window.labctlPlots).some(p => p.data[0].length === 4)",
                timeout=20_000,
            )
            assert not errors, errors
        finally:
            browser.close()
