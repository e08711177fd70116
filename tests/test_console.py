"""The browser console, end to end: headless Chromium (Debian's /usr/bin/chromium, driven by
Playwright) against `trackbench serve` on 127.0.0.1 with a temporary SQLite database and the
emulated bench (a real worker process).

An operator signs in, edits a profile and sees the server's validation message at the field,
saves it and runs it, watches the live charts advance, presses the e-stop and sees the bench
confirm it, aborts another run (after a confirmation), opens the results, overlays two runs,
zooms a trace, downloads a CSV and opens the 3D view. A second server is killed under a live
view: the console shows the connection lost (never a stale "running") and picks up the run's
real state when the server is back.

Each step is its own test, in its own browser context, on one server for the module (the lost
connection has its own, since it kills it): a test that needs the bench first makes it idle,
whatever an earlier test left, so any test runs alone or in any order, and one failure does not
hide the others. The tests observe only what an operator or the network sees: the page's DOM,
its canvas pixels, the API. Every page is saved as a screenshot under out/screenshots/.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from core.profiles import preset
from tests.server_process import Server

pytestmark = pytest.mark.browser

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


def poll(fetch: Callable[[], dict], done: Callable[[dict], bool], what: str) -> dict:
    """Fetch until `done` says so (60 s at most); the last answer."""
    deadline = time.monotonic() + 60
    while True:
        answer = fetch()
        if done(answer):
            return answer
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: still {answer}")
        time.sleep(0.1)


def wait_run(http: httpx.Client, run_id: int, states: tuple[str, ...]) -> dict:
    return poll(lambda: http.get(f"/api/runs/{run_id}").json(),
                lambda run: run["state"] in states, f"run {run_id} to end {states}")


def bench_status(http: httpx.Client) -> dict:
    return http.get("/api/benches/emulated").json()["status"]


def make_bench_idle(http: httpx.Client) -> None:
    """Whatever an earlier test left: its run aborted, the e-stop released, the queue
    resumed."""
    status = bench_status(http)
    if status["run_id"] is not None:
        http.post(f"/api/runs/{status['run_id']}/abort")
        status = poll(lambda: bench_status(http), lambda s: s["run_id"] is None,
                      "the bench to end its run")
    if status["state"] == "estopped":
        http.post("/api/benches/emulated/reset").raise_for_status()
    http.post("/api/benches/emulated/resume").raise_for_status()  # a reset pauses the queue
    poll(lambda: bench_status(http), lambda s: s["state"] == "idle", "the bench to be idle")


def long_run(http: httpx.Client) -> int:
    """A real-time run that lasts long enough to be stopped by a test."""
    profile = http.post("/api/profiles", json={"spec": short_spec("long", 60.0, 3.0)}).json()
    return http.post("/api/runs", json={"profile_id": profile["id"]}).json()["id"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    database = tmp_path_factory.mktemp("console") / "console.db"
    server = Server(f"sqlite:///{database}", VIEW3D).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def http(server: Server) -> Iterator[httpx.Client]:
    client = api_client(server)
    yield client
    client.close()


@pytest.fixture
def idle_bench(http: httpx.Client) -> None:
    make_bench_idle(http)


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


def shot(page: Any, name: str, timeout_ms: float = TIMEOUT_MS) -> None:
    page.evaluate("window.scrollTo(0, 0)")  # the sticky header then sits at the top
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True, timeout=timeout_ms)


def sign_in(page: Any, server: Server) -> None:
    page.goto(f"{server.url}/")  # "/" redirects to the console, which asks to sign in
    page.wait_for_selector("#username")
    page.fill("#username", "admin")
    page.fill("#password", server.admin_password)
    page.click("button[type=submit]")
    page.wait_for_selector("#benches .bench[data-bench=emulated]")


@pytest.fixture
def operator(page: Any, server: Server) -> Any:
    """A page signed in as the admin, on the benches overview."""
    sign_in(page, server)
    return page


def field_error(page: Any, path: str) -> str:
    return page.locator(f"[data-path='{path}']").locator("xpath=..").locator(
        ".field-error").inner_text()


# The rightmost column of the speed chart's canvas that the left side's lines (blue: b - r > 80)
# colour, as a fraction of its width: it moves right as the live chart draws newer samples.
DRAWN_RIGHT = """() => {
  const canvas = document.querySelector("[data-chart=speed] canvas");
  const {width, height} = canvas;
  const pixels = canvas.getContext("2d").getImageData(0, 0, width, height).data;
  let right = -1;
  for (let i = 0; i < pixels.length; i += 4) {
    if (pixels[i + 2] - pixels[i] > 80) right = Math.max(right, (i / 4) % width);
  }
  return right / width;
}"""


# Pixels of the speed preview's canvas in the shade of a disturbance band (translucent orange).
BAND_PIXELS = """() => {
  const canvas = document.querySelector("[data-chart=preview-speed] canvas");
  const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let n = 0;
  for (let i = 0; i < pixels.length; i += 4) {
    const [r, g, b, a] = [pixels[i], pixels[i + 1], pixels[i + 2], pixels[i + 3]];
    // the band's orange, translucent (the canvas is transparent where nothing else is drawn)
    if (Math.abs(r - 239) < 20 && Math.abs(g - 108) < 25 && b < 30 && a > 10 && a < 90) n += 1;
  }
  return n;
}"""


def test_a_wrong_password_is_refused_then_the_benches_show(page: Any, server: Server) -> None:
    page.goto(f"{server.url}/")
    page.wait_for_selector("#username")
    page.fill("#username", "admin")
    page.fill("#password", "not the password")
    page.click("button[type=submit]")
    page.wait_for_selector("#signin-error:has-text('Incorrect')")
    assert page.locator("#nav").is_hidden()
    shot(page, "signin")
    page.fill("#password", server.admin_password)
    page.click("button[type=submit]")
    page.wait_for_selector("[data-bench=emulated] .badge[data-state]")
    assert page.locator("#nav").is_visible()
    shot(page, "benches")

    page.click("#nav a[data-nav=profiles]")
    page.wait_for_selector("#presets tr[data-preset=load-steering-test]")
    shot(page, "profiles")


def with_section_echo(route: Any) -> None:
    """The preview's answer, a refusal also naming the whole segments list (as pydantic's
    union errors did: "Tuple should have at least 1 item" beside the bad cell's own)."""
    answer = route.fetch()
    body = answer.json()
    if answer.status == 422:
        body["detail"].append({"loc": ["body", "spec", "segments"],
                               "msg": "Tuple should have at least 1 item"})
    route.fulfill(response=answer, json=body)


def test_the_editor_shows_each_server_message_at_its_field(operator: Any, server: Server) -> None:
    page = operator
    page.route(re.compile(r".*/api/profiles/preview$"), with_section_echo)
    page.goto(f"{server.url}/console/#/profiles/new?preset=straight")
    page.wait_for_selector("#profile-valid")
    page.fill("[data-path='segments.0.end']", "ten")
    page.wait_for_selector("#profile-invalid")
    assert "valid number" in field_error(page, "segments.0.end")
    assert page.get_attribute("[data-path='segments.0.end']", "aria-invalid") == "true"
    # at its own field only: not echoed on the segments box ("Tuple should have at least 1 item")
    assert page.locator(".field-error:not(:empty)").all_inner_texts() == [
        field_error(page, "segments.0.end")]
    assert page.locator("[aria-invalid=true]").count() == 1
    page.fill("[data-path='segments.0.end']", "5")
    page.fill("[data-path='segments.1.slope_deg']", "60")
    page.wait_for_selector("[data-path='segments.1.slope_deg'][aria-invalid=true]")
    assert "45" in field_error(page, "segments.1.slope_deg")
    assert field_error(page, "segments.0.end") == ""
    shot(page, "editor-error")
    page.fill("[data-path='segments.1.slope_deg']", "0")
    page.wait_for_selector("#profile-valid")
    assert page.locator("[aria-invalid=true]").count() == 0
    page.wait_for_selector("[data-chart=preview-speed] canvas")
    assert page.evaluate(BAND_PIXELS) == 0
    page.click("button:has-text('Add torque-pulse')")  # 0.5 s from 0 s
    page.fill("[data-path='disturbances.0.start']", "5")
    page.wait_for_function(f"({BAND_PIXELS})() > 100")  # the pulse drawn on the preview


def test_a_saved_profile_runs_and_its_live_charts_advance(operator: Any, server: Server,
                                                          http: httpx.Client,
                                                          idle_bench: None) -> None:
    page = operator
    page.goto(f"{server.url}/console/#/profiles/new?preset=straight")
    page.wait_for_selector("#profile-valid")
    page.fill("[data-path='name']", "console straight")
    page.wait_for_selector("#profile-valid")
    page.wait_for_selector("[data-chart=preview-speed] canvas")
    shot(page, "editor")

    page.click("#save-run")
    page.wait_for_url(re.compile(r"#/runs/\d+/live$"))
    run_id = int(re.search(r"/runs/(\d+)/live", page.url).group(1))
    assert http.get(f"/api/runs/{run_id}").json()["profile_name"] == "console straight"
    page.wait_for_selector("#run-state .badge[data-state=running]")
    page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 1")
    first = page.evaluate(DRAWN_RIGHT)
    assert first > 0  # the lines are drawn
    page.wait_for_function(f"({DRAWN_RIGHT})() > {first + 0.02}", polling=100)
    page.wait_for_selector("[data-indicator='Drives'].ok")
    shot(page, "live")


def test_the_estop_stops_the_run_and_the_bench_confirms_it(operator: Any, server: Server,
                                                           http: httpx.Client,
                                                           idle_bench: None) -> None:
    page = operator
    run_id = long_run(http)
    page.goto(f"{server.url}/console/#/runs/{run_id}/live")
    page.wait_for_selector("#run-state .badge[data-state=running]")
    page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 0.5")
    page.click("#estop")  # no confirmation
    page.wait_for_selector("#estop-status[data-result=confirmed]")
    assert "bench confirmed the stop" in page.inner_text("#estop-status")
    page.wait_for_selector("#run-state .badge[data-state=aborted]")
    page.wait_for_selector("#live-ended.stopped")  # red: the bench was e-stopped
    assert "by admin" in page.inner_text("#latch [data-latched=emulated]")  # the red banner
    shot(page, "estop")
    assert bench_status(http)["state"] == "estopped"
    assert http.get(f"/api/runs/{run_id}").json()["state"] == "aborted"


def test_the_bench_is_released_and_a_run_aborted_after_a_confirmation(
        operator: Any, server: Server, http: httpx.Client, idle_bench: None) -> None:
    page = operator
    http.post("/api/benches/emulated/estop").raise_for_status()
    page.goto(f"{server.url}/console/#/benches")
    page.click("[data-bench=emulated] button:has-text('Reset e-stop')")
    page.wait_for_selector("[data-bench=emulated] .badge[data-state=idle]")
    # a reset pauses the queue (issue 12); until the console has its resume, the API resumes it
    http.post("/api/benches/emulated/resume").raise_for_status()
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


@pytest.fixture(scope="module")
def finished(http: httpx.Client) -> dict[str, Any]:
    """Two completed runs (a straight and a turn on a ramp, as fast as possible) and an
    aborted one (queued on hold, then cancelled)."""
    make_bench_idle(http)
    specs = [short_spec("quick straight", 3.0, 2.0),
             short_spec("quick turn on a ramp", 3.0, 3.0, curvature=1 / 30, slope_deg=8.0)]
    profiles = [http.post("/api/profiles", json={"spec": spec}).json() for spec in specs]
    runs = [http.post("/api/runs", json={"profile_id": p["id"], "realtime": False}).json()
            for p in profiles]
    done = [wait_run(http, r["id"], ("completed", "failed", "aborted")) for r in runs]
    assert [r["state"] for r in done] == ["completed", "completed"]
    held = http.post("/api/runs", json={"profile_id": profiles[0]["id"], "hold": True}).json()
    http.post(f"/api/runs/{held['id']}/abort").raise_for_status()
    assert wait_run(http, held["id"], ("aborted",))["state"] == "aborted"
    return {"completed": [r["id"] for r in runs], "aborted": held["id"]}


def test_results_filter_by_state_and_overlay_two_runs(operator: Any, server: Server,
                                                      finished: dict[str, Any]) -> None:
    page = operator
    completed = finished["completed"]
    page.goto(f"{server.url}/console/#/results")
    page.wait_for_selector(f"#runs tr[data-run='{finished['aborted']}']")
    page.select_option("#filter-state", "completed")
    page.wait_for_selector(f"#runs tr[data-run='{finished['aborted']}']", state="detached")
    for run_id in completed:
        page.check(f"#runs input[data-run='{run_id}']")
    states = page.locator("#runs tbody tr td:nth-child(5) .badge").all_inner_texts()
    assert set(states) == {"completed"}
    shot(page, "results")
    page.click("#overlay")
    page.wait_for_selector("#overlay-charts [data-chart=speed_l] canvas")
    assert page.locator("#overlay-runs tr[data-run]").count() == 2
    series = page.evaluate("document.querySelectorAll('[data-chart=speed_l] .u-series').length")
    assert series == 3  # time + one line per run
    shot(page, "overlay")


def test_a_run_page_zooms_to_every_sample_and_downloads_a_csv(
        operator: Any, server: Server, http: httpx.Client, finished: dict[str, Any],
        tmp_path: Path) -> None:
    page = operator
    run_id = finished["completed"][1]
    page.goto(f"{server.url}/console/#/runs/{run_id}")
    page.wait_for_selector("#metrics tr[data-metric='Sync deviation, max'] .badge.pass")
    verdict = http.get(f"/api/runs/{run_id}").json()["verdict"]
    assert page.get_attribute("#verdict", "data-verdict") == verdict
    assert f"Verdict: {verdict.upper()}" in page.inner_text("#verdict")
    page.fill("#note-text", "torque flange recalibrated")
    page.click("#add-note")
    page.wait_for_selector("#notes li:has-text('torque flange recalibrated')")
    with page.expect_download() as report:
        page.click("#report-downloads button[data-report=pdf]")
    assert report.value.suggested_filename == f"run-{run_id}-report.pdf"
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
    assert download.value.suggested_filename == f"run-{run_id}.csv"
    assert lines[0].startswith("time [s],speed_l [rad/s]") and len(lines) == 3001


def test_the_3d_view_opens_on_its_own_port_with_the_run(operator: Any, server: Server,
                                                         http: httpx.Client,
                                                         finished: dict[str, Any]) -> None:
    page = operator
    run_id = finished["completed"][1]
    page.goto(f"{server.url}/console/#/runs/{run_id}")
    page.wait_for_selector("#open-3d")
    with page.context.expect_page() as popup:
        page.click("#open-3d")
    viewer = popup.value
    viewer.wait_for_url(re.compile(r"^http://127\.0\.0\.1:\d+/$"))
    viewer.wait_for_selector("canvas")
    assert http.get("/api/console/view3d").json()["run_id"] == run_id
    # the console named the address before it sent the tab there (a page in the background:
    # read at once, not polled by animation frames, which a background tab does not get)
    assert page.evaluate("document.querySelector('#view3d-link a')?.href") == viewer.url
    viewer.bring_to_front()  # a tab in the background draws no frame to screenshot
    viewer.wait_for_timeout(4000)  # let the scene arrive and fade in (software WebGL)
    shot(viewer, "view3d", timeout_ms=90_000)  # a software WebGL frame on a loaded machine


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
