"""The console on a phone (390×844) and a desktop (1440×900), in Debian's chromium: every page
keeps the E-STOP whole inside the viewport (at least 44×44 CSS px), never scrolls sideways, and
axe-core finds no serious or critical accessibility violation; the live page shows progress and
readouts during a run and draws gaps in the live data as gaps; an e-stop puts a red banner on
every page until the reset, a paused queue offers Resume naming the run that starts; the overlay
table lists each measurement of both runs. Screenshots of every page at both sizes go to
out/screenshots/<page>-<size>.png.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.server_process import Server
from tests.test_console import (
    CHROMIUM,
    SHOTS,
    TIMEOUT_MS,
    VIEW3D,
    api_client,
    bench_status,
    make_bench_idle,
    short_spec,
    wait_run,
)

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[1]
AXE = REPO / "web" / "node_modules" / "axe-core" / "axe.min.js"
SIZES = {"phone": (390, 844), "desktop": (1440, 900)}


def long_run(http: httpx.Client) -> int:
    """A real-time run of 60 s (two segments of 30 s at 3 m/s), a profile of its own."""
    long_run.count = getattr(long_run, "count", 0) + 1
    spec = short_spec(f"long {long_run.count}", 60.0, 3.0)
    profile = http.post("/api/profiles", json={"spec": spec}).json()
    return http.post("/api/runs", json={"profile_id": profile["id"]}).json()["id"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    server = Server(f"sqlite:///{tmp_path_factory.mktemp('layout') / 'layout.db'}", VIEW3D).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def http(server: Server) -> Iterator[httpx.Client]:
    client = api_client(server)
    yield client
    client.close()


@pytest.fixture(scope="module")
def runs(http: httpx.Client) -> list[int]:
    """Two completed runs (as fast as possible): a straight and a turn on a ramp."""
    make_bench_idle(http)
    specs = [short_spec("quick straight", 3.0, 2.0),
             short_spec("quick turn", 3.0, 3.0, curvature=1 / 30, slope_deg=8.0)]
    ids = []
    for spec in specs:
        profile = http.post("/api/profiles", json={"spec": spec}).json()
        run = http.post("/api/runs", json={"profile_id": profile["id"], "realtime": False}).json()
        assert wait_run(http, run["id"], ("completed",))["state"] == "completed"
        ids.append(run["id"])
    return ids


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        yield chromium
        chromium.close()


def new_page(browser: Any, size: str) -> Any:
    width, height = SIZES[size]
    context = browser.new_context(viewport={"width": width, "height": height}, bypass_csp=True)
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    page.errors = []
    page.on("pageerror", lambda error: page.errors.append(str(error)))
    return page


def sign_in(page: Any, server: Server) -> None:
    page.goto(f"{server.url}/console/#/signin")
    page.fill("#username", "admin")
    page.fill("#password", server.admin_password)
    page.click("button[type=submit]")
    page.wait_for_selector("#benches .bench[data-bench=emulated]")


def layout_problems(page: Any) -> list[str]:
    """What is wrong with the page as shown: the E-STOP's box, sideways scrolling."""
    problems = []
    width, height = page.evaluate("[innerWidth, innerHeight]")
    box = page.locator("#estop").bounding_box()
    if box is None:
        problems.append("no E-STOP shown")
    else:
        if box["x"] < 0 or box["y"] < 0 or box["x"] + box["width"] > width + 0.5 \
                or box["y"] + box["height"] > height + 0.5:
            problems.append(f"E-STOP {box} outside the {width}x{height} viewport")
        if box["width"] < 44 or box["height"] < 44:
            problems.append(f"E-STOP {box['width']}x{box['height']} smaller than 44x44")
    scroll = page.evaluate("document.scrollingElement.scrollWidth")
    if scroll > width:
        wide = page.evaluate("""(width) => [...document.querySelectorAll('body *')]
          .filter((el) => el.getBoundingClientRect().right > width + 1)
          .slice(-3).map((el) => el.tagName + '.' + el.className + '#' + el.id)""", width)
        problems.append(f"scrolls sideways: {scroll} > {width} ({wide})")
    return problems


def axe_violations(page: Any) -> list[str]:
    """axe-core's serious and critical violations on the page as shown."""
    if not page.evaluate("typeof window.axe !== 'undefined'"):
        page.add_script_tag(path=str(AXE))
    result = page.evaluate("axe.run(document, {resultTypes: ['violations']})")
    return [f"{v['id']} ({v['impact']}): {v['help']} at "
            f"{[n['target'] for n in v['nodes']][:3]}"
            for v in result["violations"] if v["impact"] in ("serious", "critical")]


def check(page: Any, name: str, size: str) -> list[str]:
    page.evaluate("window.scrollTo(0, 0)")
    problems = [f"{name}: {p}" for p in layout_problems(page) + axe_violations(page)]
    page.screenshot(path=str(SHOTS / f"{name}-{size}.png"), full_page=True)
    if size == "phone":  # the narrowest screen the console is made for, too
        page.set_viewport_size({"width": 360, "height": 640})
        page.wait_for_timeout(300)  # the charts follow their panels' width
        problems += [f"{name} at 360 px: {p}" for p in layout_problems(page)]
        page.set_viewport_size({"width": SIZES[size][0], "height": SIZES[size][1]})
    return problems


def pages(runs: list[int]) -> list[tuple[str, str, str]]:
    """(name, route, what to wait for) of every page of the console."""
    a, b = runs
    return [
        ("benches", "#/benches", "#benches .bench .badge[data-state]"),
        ("profiles", "#/profiles", "#presets tr[data-preset]"),
        ("editor", "#/profiles/new?preset=load-steering-test", "#profile-valid"),
        ("results", "#/results", f"#runs tr[data-run='{b}']"),
        ("run", f"#/runs/{b}", "#metrics tr[data-metric]"),
        ("live-ended", f"#/runs/{b}/live", "#live-ended"),
        ("overlay", f"#/overlay?runs={a},{b}", "#overlay-charts [data-chart] canvas"),
    ]


@pytest.mark.parametrize("size", SIZES)
def test_every_page_fits_keeps_the_estop_whole_and_is_accessible(
        browser: Any, server: Server, http: httpx.Client, runs: list[int], size: str) -> None:
    page = new_page(browser, size)
    page.goto(f"{server.url}/console/#/signin")
    page.wait_for_selector("#username")
    problems = check(page, "signin", size)
    sign_in(page, server)
    for name, route, ready in pages(runs):
        page.goto(f"{server.url}/console/{route}")
        page.wait_for_selector(ready)
        page.wait_for_timeout(300)  # charts take their panel's width
        problems += check(page, name, size)
    make_bench_idle(http)
    run_id = long_run(http)
    page.goto(f"{server.url}/console/#/runs/{run_id}/live")
    page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 0.5")
    problems += check(page, "live", size)
    http.post("/api/benches/emulated/estop").raise_for_status()
    wait_run(http, run_id, ("aborted",))
    page.wait_for_selector("#latch [data-latched=emulated]")
    problems += check(page, "latched", size)
    make_bench_idle(http)
    assert not page.errors, page.errors
    page.context.close()
    assert not problems, "\n".join(problems)


def test_the_live_page_shows_progress_and_readouts_during_a_run(
        browser: Any, server: Server, http: httpx.Client) -> None:
    page = new_page(browser, "phone")
    sign_in(page, server)
    make_bench_idle(http)
    run_id = long_run(http)  # 60 s, two segments of 30 s
    page.goto(f"{server.url}/console/#/runs/{run_id}/live")
    page.wait_for_function("Number(document.getElementById('run-time').dataset.t) > 1")
    progress = page.inner_text("#progress")
    assert re.search(r"of 60\.0 s", progress), progress
    assert "remaining" in progress and "segment 1 of 2" in progress, progress
    for name in ("speed_l", "target_speed_l", "torque_l", "speed_r", "sync_error"):
        text = page.inner_text(f"#readouts [data-readout={name}] .reading")
        assert re.fullmatch(r"-?\d+\.\d+", text.strip()), (name, text)
    target = float(page.inner_text("#readouts [data-readout=target_speed_l] .reading"))
    assert 0 < target <= 3.0 / 0.265 * 1.01  # starting up to 3 m/s over the sprocket radius
    assert page.get_attribute("#run-state .badge", "data-state") == "running"
    http.post(f"/api/runs/{run_id}/abort").raise_for_status()
    page.wait_for_selector("#live-ended")
    assert page.locator("#indicators .indicator.ok").count() == 0  # grey once nothing runs
    assert not page.errors, page.errors
    page.context.close()


# Draw a live chart of a buffer with no samples between 2 s and 6 s; count the speed chart's
# blue pixels (the left side's lines) in the columns of 3..5 s and of 6.5..8.5 s.
GAP_PIXELS = """async () => {
  const {SampleBuffer} = await import("./js/live.js");
  const {LiveCharts} = await import("./js/charts.js");
  const buffer = new SampleBuffer(["speed_l", "target_speed_l", "speed_r", "target_speed_r",
                                   "torque_l", "torque_r", "sync_error", "road_load_l",
                                   "road_load_r", "inertia_l", "inertia_r", "flags"], 20);
  const frame = (t0, t1) => {
    const time = [];
    for (let t = t0; t < t1; t += 0.001) time.push(Math.round(t * 1000) / 1000);
    return [time, {speed_l: time.map(() => 5), target_speed_l: time.map(() => 5)}];
  };
  buffer.append(...frame(0, 2));
  buffer.append(...frame(6, 9));
  const box = document.createElement("div");
  box.style.width = "800px";
  document.body.append(box);
  const charts = new LiveCharts(box, buffer, {windowSeconds: 10});
  charts.draw();
  await new Promise((resolve) => setTimeout(resolve, 300));
  const {chart} = charts.entries[0];
  const canvas = chart.ctx.canvas;
  const pixels = chart.ctx.getImageData(0, 0, canvas.width, canvas.height).data;
  const blueIn = (t0, t1) => {
    const x0 = Math.round(chart.valToPos(t0, "x", true));
    const x1 = Math.round(chart.valToPos(t1, "x", true));
    let n = 0;
    for (let i = 0; i < pixels.length; i += 4) {
      const x = (i / 4) % canvas.width;
      if (x >= x0 && x <= x1 && pixels[i + 2] - pixels[i] > 80) n += 1;
    }
    return n;
  };
  const result = {gap: blueIn(3, 5), data: blueIn(6.5, 8.5)};
  charts.destroy();
  box.remove();
  return result;
}"""


def test_gaps_in_the_live_data_stay_gaps(browser: Any, server: Server) -> None:
    page = new_page(browser, "desktop")
    sign_in(page, server)
    blue = page.evaluate(GAP_PIXELS)
    assert blue["data"] > 100  # the line is drawn where there are samples
    assert blue["gap"] == 0  # and nothing joins the samples across the gap
    page.context.close()


def test_an_estop_shows_a_red_banner_until_reset_then_resume_names_the_next_run(
        browser: Any, server: Server, http: httpx.Client) -> None:
    page = new_page(browser, "phone")
    sign_in(page, server)
    make_bench_idle(http)
    page.focus("#estop")
    page.keyboard.press("Enter")  # the keyboard fires it too
    # any outcome, then which: a stop not confirmed fails with the console's words, not a timeout
    page.wait_for_selector("#estop-status[data-result]:not([data-result=pending])")
    outcome = page.get_attribute("#estop-status", "data-result")
    assert outcome == "confirmed", (outcome, page.inner_text("#estop-status"), bench_status(http))
    for route in ("#/profiles", "#/results", "#/benches"):  # on every page
        page.goto(f"{server.url}/console/{route}")
        banner = page.inner_text("#latch [data-latched=emulated]")
        assert "E-STOPPED" in banner and "by admin" in banner, banner
    page.click("#latch [data-reset=emulated]")
    assert "paused" in page.inner_text("#confirm-text")
    page.click("#confirm-ok")
    page.wait_for_selector("#latch [data-latched]", state="detached")
    page.wait_for_selector("#estop-status[data-result]", state="detached")  # feedback cleared
    assert bench_status(http)["state"] == "idle"

    # The reset paused the queue (a reset never starts motion): a run queued now waits, and
    # the console's Resume names it before anything starts.
    page.wait_for_selector("#latch [data-paused=emulated]")
    waiting = long_run(http)
    assert http.get(f"/api/runs/{waiting}").json()["waiting"] == "bench paused"
    page.wait_for_selector(f"#latch [data-paused=emulated]:has-text('run {waiting}')")
    assert wait_run(http, waiting, ("queued",))["state"] == "queued"  # still waiting
    page.click("#latch [data-resume=emulated]")
    assert f"run {waiting}" in page.inner_text("#confirm-text").lower()
    with page.expect_request(re.compile(r".*/api/benches/emulated/resume$")) as resume:
        page.click("#confirm-ok")
    assert resume.value.method == "POST"
    wait_run(http, waiting, ("running",))
    page.wait_for_selector("#latch [data-paused]", state="detached")
    # Pause by hand: no confirmation, and the bench says so.
    with page.expect_request(re.compile(r".*/api/benches/emulated/pause$")) as pause:
        page.goto(f"{server.url}/console/#/benches")
        page.click("[data-bench=emulated] button[data-pause=emulated]")
    assert pause.value.method == "POST"
    page.wait_for_selector("#latch [data-paused=emulated]")
    assert bench_status(http)["paused"] is True
    http.post(f"/api/runs/{waiting}/abort")
    make_bench_idle(http)
    assert not page.errors, page.errors
    page.context.close()


def test_a_keyboard_estop_in_the_pages_first_second_is_sent(
        browser: Any, server: Server, http: httpx.Client) -> None:
    # The console ignores a click within 1 s of the e-stop's pointer-down (the pointer fired it
    # already). With no pointer-down yet, a keyboard e-stop in the page's first second was
    # dropped: nothing sent, the status "pending" for good (issue 18, 2 of 4 suites). The page's
    # clock here always reads 0.5 s since its load, whatever the machine's speed.
    page = new_page(browser, "desktop")
    page.add_init_script("performance.now = () => 500;")
    sign_in(page, server)
    make_bench_idle(http)
    with page.expect_request(re.compile(r".*/api/benches/emulated/estop$")) as sent:
        page.focus("#estop")
        page.keyboard.press("Enter")
    assert sent.value.method == "POST"
    page.wait_for_selector("#estop-status[data-result]:not([data-result=pending])")
    outcome = page.get_attribute("#estop-status", "data-result")
    assert outcome == "confirmed", (outcome, page.inner_text("#estop-status"), bench_status(http))
    make_bench_idle(http)
    page.context.close()


def test_the_overlay_table_lists_each_measurement_of_both_runs(
        browser: Any, server: Server, http: httpx.Client, runs: list[int]) -> None:
    page = new_page(browser, "desktop")
    sign_in(page, server)
    a, b = runs
    page.goto(f"{server.url}/console/#/overlay?runs={a},{b}")
    page.wait_for_selector("#compare tr[data-measurement]")
    for column, run_id in enumerate(runs):
        for m in http.get(f"/api/runs/{run_id}").json()["measurements"]:
            row = page.locator(f"#compare tr[data-measurement='{m['name']}']")
            cell = row.locator("td.num").nth(column)
            if m["value"] is None:  # not measured (the run had no such phase)
                assert cell.get_attribute("data-value") == "" and "—" in cell.inner_text(), m
                continue
            assert float(cell.get_attribute("data-value")) == pytest.approx(m["value"]), m
            assert m["unit"] in cell.inner_text()
    assert page.locator("#compare tr[data-record]").count() > 3  # the run records too
    page.wait_for_selector("#overlay-diff [data-chart] canvas")  # B − A of one channel
    page.click(f"#overlay-runs button[data-remove='{b}']")
    page.wait_for_url(re.compile(rf"runs={a}$|runs={a}&"))
    page.context.close()


def test_not_confirmed_goes_once_the_bench_state_is_known_again(
        browser: Any, server: Server, http: httpx.Client) -> None:
    page = new_page(browser, "desktop")
    sign_in(page, server)
    make_bench_idle(http)
    unreachable = re.compile(r".*/api/benches.*")
    page.route(unreachable, lambda route: route.abort())  # the server cannot be reached
    page.click("#estop")
    page.wait_for_selector("#estop-status[data-result=unconfirmed]")
    assert "Use the hardware e-stop" in page.inner_text("#estop-status")
    http.post("/api/benches/emulated/estop").raise_for_status()  # the hardware path latched it
    page.unroute(unreachable)
    page.wait_for_selector("#latch [data-latched=emulated]")
    page.wait_for_selector("#estop-status[data-result]", state="detached")
    make_bench_idle(http)
    page.wait_for_selector("#latch [data-latched]", state="detached")
    page.context.close()


def test_a_queued_run_shows_nothing_green(browser: Any, server: Server,
                                          http: httpx.Client) -> None:
    page = new_page(browser, "phone")
    sign_in(page, server)
    profile = http.post("/api/profiles", json={"spec": short_spec("held", 5.0, 2.0)}).json()
    held = http.post("/api/runs", json={"profile_id": profile["id"], "hold": True}).json()
    page.goto(f"{server.url}/console/#/runs/{held['id']}/live")
    page.wait_for_selector("#run-state .badge[data-state=queued]")
    page.wait_for_selector("#indicators .indicator")
    assert page.locator("#indicators .indicator").count() == \
        page.locator("#indicators .indicator.unknown").count()  # grey: nothing runs yet
    assert set(page.locator("#readouts .reading").all_inner_texts()) == {"—"}
    assert page.locator("#readouts.idle").count() == 1
    http.post(f"/api/runs/{held['id']}/abort").raise_for_status()
    page.wait_for_selector("#run-state .badge[data-state=aborted]")
    assert not page.errors, page.errors
    page.context.close()


def test_the_bench_card_shows_the_last_chamber_reading_of_a_run(
        browser: Any, server: Server, http: httpx.Client) -> None:
    make_bench_idle(http)
    spec = short_spec("cold card", 1.0, 2.0)
    spec["environment"] = {"conditioning": {"temperature_c": -10.0, "hold_time": 300.0}}
    profile = http.post("/api/profiles", json={"spec": spec}).json()
    run = http.post("/api/runs", json={"profile_id": profile["id"], "realtime": False}).json()
    assert wait_run(http, run["id"], ("completed",))["state"] == "completed"
    reading = bench_status(http)["chamber"]
    assert reading["run_id"] == run["id"] and abs(reading["temperature_c"] + 10.0) <= 1.0
    page = new_page(browser, "phone")
    sign_in(page, server)
    card = page.wait_for_selector("[data-bench=emulated] [data-chamber=emulated]")
    text = card.inner_text()
    assert f"{reading['temperature_c']:.1f} °C" in text and "set-point -10.0 °C" in text
    assert f"run {run['id']}" in text and "no alarm" in text
    assert not layout_problems(page) and not page.errors, page.errors
    page.context.close()
