"""The dashboard in real headless Chromium (Debian's chromium, driven by Playwright): during a
faulty run the page turns the faulty cell red and lists the alarm, live through SSE. A
screenshot is saved to ``test-artifacts/dashboard.png``."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from .procs import ENV, Service, _sim, start_service, start_thin_fleet

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
ONSET = 2100
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
#: flags for a closed network (the machine refuses Chromium's background connections)
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise AssertionError("no chromium on PATH: .ci/run installs Debian's chromium package")
    return path


@contextmanager
def dashboard(svc: Service) -> Iterator[Any]:
    """The service's dashboard page in headless Chromium (closed on exit)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(f"{svc.api}/", wait_until="domcontentloaded")
            yield page
        finally:
            browser.close()


def test_faulty_cell_turns_red_and_the_alarm_appears(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    sim = subprocess.Popen(
        _sim(svc, "--fault", f"filter=2,param=d11,change=1%,at={ONSET}", speed=250.0),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        svc.wait_fleet()
        with dashboard(svc) as page:
            # calibrated: every cell healthy, before the fault
            page.wait_for_selector(
                '#map rect[data-filter="2"][data-status="healthy"]', timeout=60_000
            )
            assert page.locator("#map rect.cell").count() == 4
            page.wait_for_selector(
                '#map rect[data-filter="2"][data-status="faulty"]', timeout=90_000
            )
            page.wait_for_selector("#alarms li.faulty", timeout=10_000)
            alarms = page.locator("#alarms li").all_inner_texts()
            assert any("filter 2" in a and "faulty" in a for a in alarms), alarms
            for l in (0, 1, 3):
                cell = page.locator(f'#map rect[data-filter="{l}"]')
                assert cell.get_attribute("data-status") == "healthy"
            fill = page.eval_on_selector(
                '#map rect[data-filter="2"]', "e => getComputedStyle(e).fill"
            )
            assert fill == "rgb(214, 47, 47)", fill  # the stylesheet's --faulty red
            assert page.locator("#map polyline").count() >= 1  # fused tracks drawn
            assert page.locator("#live").get_attribute("class") == "pill"  # stream open
            ARTIFACTS.mkdir(exist_ok=True)
            shot = page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
            assert shot[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        sim.kill()
        sim.wait()
        svc.stop()


@pytest.mark.slow
def test_recorded_traffic_is_drawn_on_latitude_and_longitude(tmp_path: Path) -> None:
    """A replay's grid has a geodetic reference: the page draws the cells and tracks on the
    chart (the API gives their latitudes and longitudes) and labels the corners in degrees."""
    import sys

    svc = start_service(tmp_path, "--fleet", "replay")
    sim = subprocess.run(
        [
            sys.executable,
            "-m",
            "vessel_sim",
            "replay",
            "--fleet",
            "replay",
            "--zenoh-connect",
            svc.endpoint,
            "--linger",
            "1",
        ],
        env=ENV,
        capture_output=True,
        timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    try:
        svc.wait_idle()
        tracks = svc.get("/fleets/replay/tracks").json()
        assert len(tracks["cells"]) == 4 and len(tracks["cells"][0]) == 4
        lat, lon = tracks["cells"][0][0]
        assert 50.4 < lat < 51.0 and -1.5 < lon < -0.6  # the Solent
        ship = next(s for s in tracks["ships"] if s["points"])
        assert len(ship["lat_lon"]) == len(ship["points"])
        with dashboard(svc) as page:
            page.wait_for_selector("#map polygon.cell", timeout=30_000)
            assert page.locator("#map polygon.cell").count() == 4
            page.wait_for_selector("#map polyline", timeout=30_000)
            labels = page.locator("#map text.axis").all_text_contents()
            assert any("°N" in t and "°W" in t for t in labels), labels
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard-replay.png"), full_page=True)
    finally:
        svc.stop()


def test_a_failed_calibration_is_shown_with_its_reason(tmp_path: Path) -> None:
    """Traffic too thin to calibrate on: the page says why under "Needs attention", and
    every filter's row says unmonitored with the reason."""
    svc = start_thin_fleet(tmp_path)
    try:
        with dashboard(svc) as page:
            page.wait_for_selector("#attention:not([hidden]) #problems li", timeout=30_000)
            (line,) = page.locator("#problems li").all_text_contents()
            assert line.startswith("calibration failed") and "too few" in line, line
            page.wait_for_selector('#filters tr[data-status="unmonitored"]', timeout=30_000)
            note = page.locator('#filters tr[data-filter="0"] td.note').text_content()
            assert note and "too few" in note, note
            assert page.locator("#state").text_content() == "calibration_failed"
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard-calibration.png"), full_page=True)
    finally:
        svc.stop()
