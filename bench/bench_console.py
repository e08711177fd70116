"""Frame rate of the console's live view: four live charts, a 10 s window of 1 kHz data.

A real server (uvicorn in a thread, temporary SQLite, the emulated bench's worker process)
runs a real-time test; headless Chromium (Debian's /usr/bin/chromium) opens the run's live
view, waits until the 10 s window is full, then counts frames with the browser's own clock:
``requestAnimationFrame`` time stamps over the measuring span. Reported: the median frames per
second (over 1 s buckets) and its 5th percentile, the median and 95th percentile frame
interval, the live charts' redraws per second and the median time one redraw of the four
charts takes (the page's own ``performance.now()``, uPlot's microtask included).

    .venv/bin/python -m bench.bench_console [--seconds 10] [--repeat 3]

Target: median >= 30 fps.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

from app.server import ServerThread, create_app
from app.storage import create_user, make_engine, make_sessionmaker, session_scope, upgrade
from core.profiles import preset

CHROMIUM = "/usr/bin/chromium"
USER, PASSWORD = "bench", "bench password"
TARGET_FPS = 30.0

DRAW_MEASURE = "trackbench:live-charts-draw"  # web/public/js/charts.js: one per redraw

# The page's own clock: requestAnimationFrame stamps, and the live charts' redraws as the
# User Timing measures they record (seen by a PerformanceObserver, nothing global).
MEASURE_JS = """async ([seconds, name]) => {
  const draws = [];
  const observer = new PerformanceObserver((list) => draws.push(...list.getEntriesByName(name)));
  observer.observe({type: "measure"});
  const stamps = [];
  await new Promise((resolve) => {
    const end = performance.now() + seconds * 1000;
    const tick = (t) => {
      stamps.push(t);
      if (t < end) requestAnimationFrame(tick); else resolve();
    };
    requestAnimationFrame(tick);
  });
  draws.push(...observer.takeRecords().filter((entry) => entry.name === name));
  observer.disconnect();
  return {stamps, draws: draws.length,
          drawMs: draws.reduce((sum, entry) => sum + entry.duration, 0),
          samples: draws.length ? draws[draws.length - 1].detail.samples : 0};
}"""


def long_profile(duration: float) -> dict:
    data = preset("straight").to_dict()
    data.update(name="bench console", duration=duration, stable_phase=None,
                segments=[{"start": 0.0, "end": 5.0, "speed": 4.0},
                          {"start": 5.0, "end": duration, "speed": 4.0}])
    return data


def summarise(stamps: list[float], draws: int, draw_ms: float, seconds: float) -> dict:
    """Frames per second in whole 1 s buckets, frame intervals, redraws of the charts."""
    intervals = sorted(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    buckets = [0] * int(seconds)
    for t in stamps[1:]:
        second = int((t - stamps[0]) // 1000)
        if second < len(buckets):
            buckets[second] += 1
    per_second = sorted(buckets)
    return {
        "fps_median": statistics.median(per_second),
        "fps_p5": per_second[int(0.05 * (len(per_second) - 1))],
        "interval_median_ms": statistics.median(intervals),
        "interval_p95_ms": intervals[int(0.95 * (len(intervals) - 1))],
        "redraws_per_s": draws / seconds,
        "redraw_ms": draw_ms / draws if draws else float("nan"),
    }


def measure(url: str, run_id: int, seconds: float, repeat: int) -> list[dict]:
    from playwright.sync_api import sync_playwright

    results = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(f"{url}/console/#/signin")
        page.fill("#username", USER)
        page.fill("#password", PASSWORD)
        page.click("button[type=submit]")
        page.wait_for_selector("#benches")
        page.goto(f"{url}/console/#/runs/{run_id}/live")
        page.wait_for_function("Number(document.getElementById('run-time')?.dataset.t) >= 11",
                               timeout=60_000)
        for _ in range(repeat):
            raw = page.evaluate(MEASURE_JS, [seconds, DRAW_MEASURE])
            result = summarise(raw["stamps"], raw["draws"], raw["drawMs"], seconds)
            result["window_samples"] = raw["samples"]
            results.append(result)
        browser.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measuring span per repeat")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    if not Path(CHROMIUM).exists():
        print(f"{CHROMIUM} is missing (make install)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        engine = make_engine(url)
        with session_scope(make_sessionmaker(engine)) as session:
            create_user(session, USER, "operator", PASSWORD)
        engine.dispose()
        with ServerThread(create_app(url)) as server:
            http = httpx.Client(base_url=server.url, timeout=30)
            token = http.post("/api/auth/token",
                              data={"username": USER, "password": PASSWORD}).json()["access_token"]
            http.headers["Authorization"] = f"Bearer {token}"
            deadline = time.monotonic() + 60
            while http.get("/api/health").json()["benches"].get("emulated") != "idle":
                if time.monotonic() > deadline:
                    raise SystemExit("the emulated bench did not come up")
                time.sleep(0.2)
            duration = 20.0 + args.repeat * (args.seconds + 2)
            profile = http.post("/api/profiles", json={"spec": long_profile(duration)}).json()
            run = http.post("/api/runs", json={"profile_id": profile["id"]}).json()
            try:
                results = measure(server.url, run["id"], args.seconds, args.repeat)
            finally:
                http.post(f"/api/runs/{run['id']}/abort")
    print("live view, 4 charts, 10 s window of 1 kHz data (headless Chromium, real server)")
    print(f"{'repeat':>6} {'fps med':>8} {'fps p5':>7} {'dt med ms':>9} {'dt p95 ms':>9} "
          f"{'redraw/s':>8} {'redraw ms':>9} {'samples':>8}")
    for i, r in enumerate(results, 1):
        print(f"{i:>6} {r['fps_median']:>8.1f} {r['fps_p5']:>7.1f} {r['interval_median_ms']:>9.1f} "
              f"{r['interval_p95_ms']:>9.1f} {r['redraws_per_s']:>8.1f} {r['redraw_ms']:>9.2f} "
              f"{r['window_samples']:>8}")
    median = statistics.median(r["fps_median"] for r in results)
    print(f"median fps {median:.1f} (target >= {TARGET_FPS:g}): "
          f"{'met' if median >= TARGET_FPS else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
