"""The workbench on the 100 000-row benchmark audit: server time of filtered item pages, the
server's RSS, and first paint in Chromium.

The audit is bench_scale.py's (every row its own PNG, the shipped tiny model, one
corruption, site groups, an item table in 25 000-row shards), built once in WORK and
reused. ``audit serve`` runs in its own process; 50 varied queries of 50 items each (class,
prediction, site, correctness, confidence and OOD ranges, flips, sorts, deep offsets) are
asked over HTTP, each twice, and the server time of each is read from the server's own
``Server-Timing`` header (the time inside the app, without the client). RSS is the server
process's peak (VmHWM). First paint is Chromium's first-contentful-paint of the timeline
and of an items page.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_serve.py [--rows 100000]
        [--work /tmp/bench-serve]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

from _common import ROOT
from bench_scale import audit, build


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def queries(n: int, rows: int, seed: int = 0) -> list[str]:
    """``n`` varied item queries of 50 rows each."""
    rng = random.Random(seed)
    classes = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    sites = ["plant-a", "plant-b", "plant-c", "plant-d"]
    made = []
    for k in range(n):
        parts = ["split=eval"]
        kind = k % 10
        if kind in (0, 5):
            parts += [f"true={rng.choice(classes)}", f"pred={rng.choice(classes)}"]
        if kind in (1, 6):
            parts += [f"meta.site={rng.choice(sites)}", "correct=false"]
        if kind in (2, 7):
            lo = round(rng.uniform(0.2, 0.8), 2)
            parts += [f"min.confidence={lo}", f"max.confidence={lo + 0.1:.2f}"]
        if kind in (3, 8):
            parts += ["flipped=gaussian_noise.1", f"true={rng.choice(classes)}"]
        if kind == 4:
            parts += [f"min.ood_score={rng.uniform(0, 1):.2f}", "sort=-ood_score"]
        if kind == 9:
            parts += ["sort=-confidence", f"offset={rng.randrange(0, rows // 2)}"]
        parts.append("limit=50")
        made.append("&".join(parts))
    return made


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, default=100_000)
    p.add_argument("--work", default="/tmp/bench-serve")
    p.add_argument("--queries", type=int, default=50)
    args = p.parse_args()
    import httpx

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out = work / f"audit-{args.rows}"
    if not (out / "results.json").is_file():
        t = time.perf_counter()
        manifest = build(work, args.rows)
        run = audit(manifest, out, work)
        print(f"built the {args.rows}-row audit in {time.perf_counter() - t:.0f} s "
              f"(audit {run['wall_s']:.0f} s)")
    rows = json.loads((out / "results.json").read_text())["items_table"]["rows"]
    port = _port()
    env = {**os.environ, "WASTE_AUDIT_CACHE": str(work / "cache")}
    server = subprocess.Popen([sys.executable, "-m", "audit", "serve", str(out), "--port",
                               str(port)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                httpx.get(base + "/api/audits", timeout=60)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        t = time.perf_counter()
        httpx.get(f"{base}/api/audits/audit/items?limit=1", timeout=120).raise_for_status()
        first = time.perf_counter() - t
        server_ms, wall_ms = [], []
        for q in queries(args.queries, rows):
            for _ in range(2):  # a reviewer's second look at a page
                t = time.perf_counter()
                r = httpx.get(f"{base}/audits/audit/items?{q}", timeout=60)
                wall_ms.append(1000 * (time.perf_counter() - t))
                r.raise_for_status()
                server_ms.append(float(r.headers["server-timing"].split("dur=")[1]))
        status = Path(f"/proc/{server.pid}/status").read_text()
        rss = next(int(line.split()[1]) for line in status.splitlines()
                   if line.startswith("VmHWM")) / 1024
        paint = _first_paint(base)
    finally:
        server.terminate()
        server.wait(10)

    def p95(v):
        return sorted(v)[max(0, int(round(0.95 * len(v))) - 1)]

    print(f"{rows} rows; first query (views, sha256 of the table) {first:.2f} s")
    print(f"filtered page of 50: server p95 {p95(server_ms):.0f} ms, median "
          f"{sorted(server_ms)[len(server_ms) // 2]:.0f} ms, max {max(server_ms):.0f} ms "
          f"(wall p95 {p95(wall_ms):.0f} ms) over {len(server_ms)} requests")
    print(f"server peak RSS {rss:.0f} MB")
    print("first contentful paint: " + ", ".join(f"{k} {v:.0f} ms" for k, v in paint.items()))


_FCP = """() => new Promise(resolve => {
  new PerformanceObserver(list => {
    const e = list.getEntriesByName('first-contentful-paint')[0];
    if (e) resolve(e.startTime);
  }).observe({type: 'paint', buffered: true});
  setTimeout(() => resolve(-1), 5000);
})"""


def _first_paint(base: str) -> dict[str, float]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return {}
    chromium = shutil.which("chromium")
    if chromium is None:
        return {}
    out = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page()
        for name, path in (("timeline", "/"), ("audit", "/audits/audit"),
                           ("items", "/audits/audit/items?split=eval&correct=false")):
            page.goto(base + path)
            # Headless Chromium reports paint entries asynchronously: observe, buffered.
            out[name] = page.evaluate(_FCP)
            out[f"{name} (load event)"] = page.evaluate(
                "performance.getEntriesByType('navigation')[0].loadEventEnd")
        browser.close()
    return out


if __name__ == "__main__":
    main()
