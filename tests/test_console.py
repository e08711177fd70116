"""The browser console, end to end: headless Chromium (Debian's /usr/bin/chromium, driven by
Playwright) against `trackbench serve` on 127.0.0.1 with a temporary SQLite database and the
emulated bench (a real worker process).

An operator signs in, edits a profile and sees the server's validation message at the field,
saves it and runs it, watches the live charts advance, presses the e-stop and sees the bench
confirm it, aborts another run (after a confirmation), opens the results, overlays two runs,
zooms a trace, downloads a CSV and opens the 3D view. A second server is killed under a live
view: the console shows the connection lost (never a stale "running") and picks up the run's
real state when the server is back.
Every page is saved as a screenshot under out/screenshots/.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from core.profiles import preset
from tests.server_process import Server

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
SHOTS = REPO / "out" / "screenshots"
TIMEOUT_MS = 20_000
VIEW3D = {"TRACKBENCH_VIEW3D_PORT": "0"}  # any free port for the 3D view

def short_spec(name: str, duration: float, speed: float, curvature: float = 0.0,
               slope_deg: float = 0.0) -> dict[str, Any]:
    """Start-up and cruise; with a curvature and slope, a turn on a circular ramp."""
    data = preset("straight").to_dict()
    turn = {"curvature": curvature, "slope_deg": slope_deg, "heading_mode": "follow-yaw"}
    data.update(name=name, duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": duration / 2, "speed": speed, **turn,
                           "heading_deg": 0.0},
                          {"start": duration / 2, "end": duration, "speed": speed, **turn}])
    return data


def api_client(server: Server) -> httpx.Client:
    http = httpx.Client(base_url=server.url, timeout=30)
    token = http.post("/api/auth/token", data={"username": "admin",
                                               "password": server.admin_password}).json()
    http.headers["Authorization"] = f"Bearer {token['access_token']}"
    return http


def wait_run(http: httpx.Client, run_id: int, states: tuple[str, ...]) -> dict:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        run = http.get(f"/api/runs/{run_id}").json()
        if run["state"] in states:
            return run
        time.sleep(0.1)
    raise AssertionError(f"run {run_id} stayed {run['state']}")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    # bypass_csp: the tests' own wait_for_function strings are eval'd in the page, which the
    # console's CSP forbids; tests/test_security.py checks the console under its CSP.
    context = browser.new_context(viewport={"width": 1400, "height": 1000},
                                  accept_downloads=True, bypass_csp=True)
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    yield page
    context.close()
    assert not errors, errors  # no uncaught script error on any page


def shot(page: Any, name: str) -> None:
    page.evaluate("window.scrollTo(0, 0)")  # the sticky header then sits at the top
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def sign_in(page: Any, server: Server) -> None:
    page.goto(f"{server.url}/")  # "/" redirects to the console, which asks to sign in
    page.wait_for_selector("#username")
    page.fill("#username", "admin")
    page.fill("#password", "not the password")
    page.click("button[type=submit]")
    page.wait_for_selector("#signin-error:has-text('Incorrect')")
    shot(page, "signin")
    page.fill("#password", server.admin_password)
    page.click("button[type=submit]")
    page.wait_for_selector("#benches .bench[data-bench=emulated]")


def field_error(page: Any, path: str) -> str:
    return page.locator(f"[data-path='{path}']").locator("xpath=..").locator(
        ".field-error").inner_text()


LAST_DRAWN = ("(c => c.data[0][c.data[0].length - 1])"
              "(window.__trackbench.live.charts.entries[0].chart)")


def last_drawn(page: Any) -> float:
    """Time of the last sample the speed chart has drawn."""
    return page.evaluate(LAST_DRAWN)


def test_an_operator_plans_runs_watches_stops_and_judges(page: Any, tmp_path: Path) -> None:
    server = Server(f"sqlite:///{tmp_path}/console.db", VIEW3D).start()
    try:
        operator_session(page, server, tmp_path)
    finally:
        server.stop()


def operator_session(page: Any, server: Server, tmp_path: Path) -> None:
    sign_in(page, server)
    page.wait_for_selector("[data-bench=emulated] .badge[data-state=idle]")
    shot(page, "benches")

    page.click("#nav a[data-nav=profiles]")
    page.wait_for_selector("#presets tr[data-preset=load-steering-test]")
    shot(page, "profiles")

    # the editor: a malformed field, then an out-of-range one, each explained at the field
    page.goto(f"{server.url}/console/#/profiles/new?preset=straight")
    page.wait_for_selector("#profile-valid")
    page.fill("[data-path='segments.0.end']", "ten")
    page.wait_for_selector("#profile-invalid")
    assert "valid number" in field_error(page, "segments.0.end")
    assert page.get_attribute("[data-path='segments.0.end']", "aria-invalid") == "true"
    page.fill("[data-path='segments.0.end']", "5")
    page.fill("[data-path='segments.1.slope_deg']", "60")
    page.wait_for_selector("[data-path='segments.1.slope_deg'][aria-invalid=true]")
    assert "45" in field_error(page, "segments.1.slope_deg")
    assert field_error(page, "segments.0.end") == ""
    shot(page, "editor-error")
    page.fill("[data-path='segments.1.slope_deg']", "0")
    page.fill("[data-path='name']", "console straight")
    page.wait_for_selector("#profile-valid")
    page.wait_for_selector("[data-chart=preview-speed] canvas")
    shot(page, "editor")

    # save and run it: the live charts follow the run
    page.click("#save-run")
    page.wait_for_url(re.compile(r"#/runs/\d+/live$"))
    run_id = int(re.search(r"/runs/(\d+)/live", page.url).group(1))
    page.wait_for_selector("#run-state .badge[data-state=running]")
    page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 1")
    first = last_drawn(page)
    page.wait_for_function(f"{LAST_DRAWN} > {first + 0.5}")
    page.wait_for_selector("[data-indicator='Drives'].ok")
    shot(page, "live")

    # the e-stop: no confirmation, and the bench confirms the stop
    page.click("#estop")
    page.wait_for_selector("#estop-status[data-result=confirmed]")
    assert "bench confirmed the stop" in page.inner_text("#estop-status")
    page.wait_for_selector("#run-state .badge[data-state=aborted]")
    page.wait_for_selector("#live-ended")
    shot(page, "estop")
    http = api_client(server)
    assert http.get("/api/benches/emulated").json()["status"]["state"] == "estopped"
    assert http.get(f"/api/runs/{run_id}").json()["state"] == "aborted"

    # release the bench from the overview; abort a run (after a confirmation)
    page.goto(f"{server.url}/console/#/benches")
    page.click("[data-bench=emulated] button:has-text('Reset e-stop')")
    page.wait_for_selector("[data-bench=emulated] .badge[data-state=idle]")
    page.select_option("#run-source", "preset:straight")
    page.click("#run-start")
    page.wait_for_selector("#run-state .badge[data-state=running]")
    page.click("#abort")
    page.click("#confirm button[value=cancel]")
    page.wait_for_selector("#confirm", state="hidden")
    assert page.locator("#run-state .badge[data-state=running]").count() == 1
    page.click("#abort")
    assert "Abort run" in page.inner_text("#confirm-text")
    page.click("#confirm-ok")
    page.wait_for_selector("#run-state .badge[data-state=aborted]")
    specs = [short_spec("quick straight", 3.0, 2.0),
             short_spec("quick turn on a ramp", 3.0, 3.0, curvature=1 / 30, slope_deg=8.0)]
    profiles = [http.post("/api/profiles", json={"spec": spec}).json() for spec in specs]
    runs = [http.post("/api/runs", json={"profile_id": p["id"], "realtime": False}).json()
            for p in profiles]
    done = [wait_run(http, r["id"], ("completed", "failed", "aborted")) for r in runs]
    assert [r["state"] for r in done] == ["completed", "completed"]

    page.goto(f"{server.url}/console/#/results")
    page.wait_for_selector(f"#runs tr[data-run='{runs[1]['id']}']")
    page.select_option("#filter-state", "completed")
    page.wait_for_selector(f"#runs tr[data-run='{run_id}']", state="detached")  # aborted
    for run in runs:
        page.check(f"#runs input[data-run='{run['id']}']")
    shot(page, "results")
    page.click("#overlay")
    page.wait_for_selector("#overlay-charts [data-chart=speed_l] canvas")
    assert page.locator("#overlay-runs tr[data-run]").count() == 2
    series = page.evaluate("document.querySelectorAll('[data-chart=speed_l] .u-series').length")
    assert series == 3  # time + one line per run
    shot(page, "overlay")

    # a run page: metrics, Table 1, the trace; zooming fetches every sample of the window
    page.goto(f"{server.url}/console/#/runs/{runs[1]['id']}")
    page.wait_for_selector("#metrics tr[data-metric='Sync deviation, max'] .badge.pass")
    assert page.get_attribute("#verdict", "data-verdict") == done[1]["verdict"]
    assert f"Verdict: {done[1]['verdict'].upper()}" in page.inner_text("#verdict")
    page.fill("#note-text", "torque flange recalibrated")
    page.click("#add-note")
    page.wait_for_selector("#notes li:has-text('torque flange recalibrated')")
    with page.expect_download() as report:
        page.click("#report-downloads button[data-report=pdf]")
    assert report.value.suggested_filename == f"run-{runs[1]['id']}-report.pdf"
    page.wait_for_selector("#table1 table.table1")
    page.wait_for_selector("#zoom-info[data-points]")
    assert page.get_attribute("#zoom-info", "data-downsampled") == "true"
    shot(page, "run")
    page.locator("[data-chart=speed] .u-over").scroll_into_view_if_needed()
    box = page.locator("[data-chart=speed] .u-over").bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + box["width"] * 0.40, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.44, y, steps=5)
    page.mouse.up()
    page.wait_for_selector("#zoom-info[data-downsampled=false]")
    assert "–" in page.inner_text("#zoom-info")
    shot(page, "run-zoomed")
    with page.expect_download() as download:
        page.click("#downloads button[data-format=csv]")
    path = tmp_path / "run.csv"
    download.value.save_as(path)
    lines = [line for line in path.read_text().splitlines() if not line.startswith("# ")]
    assert "# record.clock: virtual" in path.read_text()  # the run record heads the file
    assert download.value.suggested_filename == f"run-{runs[1]['id']}.csv"
    assert lines[0].startswith("time [s],speed_l [rad/s]") and len(lines) == 3001

    # the 3D view of that run, on its own port
    with page.context.expect_page() as popup:
        page.click("#open-3d")
    viewer = popup.value
    viewer.wait_for_url(re.compile(r"^http://127\.0\.0\.1:\d+/$"))
    viewer.wait_for_selector("canvas")
    assert http.get("/api/console/view3d").json()["run_id"] == runs[1]["id"]
    viewer.wait_for_timeout(4000)  # let the scene arrive and fade in (software WebGL)
    shot(viewer, "view3d")


def test_a_lost_connection_is_shown_and_never_left_running(page: Any, tmp_path: Path) -> None:
    server = Server(f"sqlite:///{tmp_path}/lost.db", VIEW3D).start()
    try:
        http = api_client(server)
        profile = http.post("/api/profiles", json={"spec": short_spec("long", 60.0, 3.0)}).json()
        run = http.post("/api/runs", json={"profile_id": profile["id"]}).json()
        http.close()
        sign_in(page, server)
        page.goto(f"{server.url}/console/#/runs/{run['id']}/live")
        page.wait_for_selector("#run-state .badge[data-state=running]")
        page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 0.5")

        server.kill()
        page.wait_for_selector("#live-lost")
        page.wait_for_selector("#run-state .badge[data-state=unknown]")
        page.wait_for_selector("#connection:not([hidden])")
        assert "Connection to the server lost" in page.inner_text("#connection")
        shot(page, "connection-lost")

        server.start()  # same port and database: the run it finds running is interrupted
        page.wait_for_selector("#connection", state="hidden")
        page.wait_for_selector("#run-state .badge[data-state=interrupted]")
        assert page.locator("#run-state .badge[data-state=running]").count() == 0
        shot(page, "connection-back")
    finally:
        server.stop()
