"""Reliability benchmark (issue 9), on loopback only: /localize under N concurrent clients
for 60 s, and /route at a fixed rate (500 requests a second) for 60 s; errors and latency
percentiles of each.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_reliability.py \\
        [--scene data/scenes/small-1] [--clients 8] [--localize-s 60] \\
        [--route-rate 500] [--route-s 60] [--keep DIR]

What runs: a redis-server, one Celery worker and the gateway (uvicorn, its own process),
as `indoornav serve` starts them, on a local store in a temporary INDOORNAV_HOME (or
--keep DIR, reused next time). The map of the scene is built through the queue once.
Then:
- localize: `--clients` threads, each sending the scene's query photos (every variant,
  positives and negatives, cycled) back to back for `--localize-s` seconds; the
  per-client rate limit is off (every client is 127.0.0.1);
- route: an open-loop load: requests are sent on a fixed schedule (`--route-rate` a
  second) over 64 keep-alive connections, whatever the answers' latency, for
  `--route-s` seconds, between pairs of points on the map's own free floor (drawn with a
  fixed seed; only pairs that route in a warm-up are kept). Latency is measured from the
  scheduled send time, so a server falling behind shows in it (no coordinated omission);
  `late_ms` says how far behind schedule sends went out.
An error is any answer other than 200, or no answer (timeout, connection lost).
Percentiles are nearest-rank. One run on a 2-core machine shared with other work.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
from service_stack import local_stack, summary, upload, wait_job  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "reliability.json"


# --- localize ---------------------------------------------------------------------------


def localize_load(base: str, map_id: str, photos: list[tuple[str, bytes, bool]],
                  clients: int, seconds: float, headers: dict | None = None) -> dict:  # fmt: skip
    """`clients` threads localising back to back for `seconds`; photos: (name, bytes,
    positive)."""
    lat: list[float] = []
    errors: list[str] = []
    found = {True: [0, 0], False: [0, 0]}  # positive -> [found, answered]
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def run(i: int) -> None:
        with httpx.Client(base_url=base, timeout=300, headers=headers or {}) as c:
            k = i
            while time.monotonic() < stop_at:
                name, data, positive = photos[k % len(photos)]
                k += clients
                t0 = time.perf_counter()
                try:
                    r = c.post(f"/v1/maps/{map_id}/localize",
                               files={"image": (name, data, "image/jpeg")})  # fmt: skip
                except httpx.HTTPError as exc:
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}")
                    continue
                ms = (time.perf_counter() - t0) * 1e3
                with lock:
                    if r.status_code != 200:
                        errors.append(f"{r.status_code}: {r.text[:200]}")
                        continue
                    lat.append(ms)
                    found[positive][0] += bool(r.json().get("found"))
                    found[positive][1] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {
        "clients": clients,
        "seconds": round(wall, 1),
        "requests": len(lat) + len(errors),
        "errors": len(errors),
        "error_samples": errors[:5],
        "throughput_per_s": round(len(lat) / wall, 2),
        "latency_ms": summary(lat),
        "found_ratio_positive": round(found[True][0] / found[True][1], 3) if found[True][1] else None,
        "found_ratio_negative": round(found[False][0] / found[False][1], 3) if found[False][1] else None,
    }  # fmt: skip


# --- route ------------------------------------------------------------------------------


def route_pairs(base: str, map_id: str, n: int = 200, seed: int = 9,
                headers: dict | None = None) -> tuple[list[bytes], dict]:  # fmt: skip
    """JSON bodies of routes between random points of the map's free floor that the route
    service answers (a warm-up that also loads the navigation mesh)."""
    from shapely.geometry import Point, shape

    with httpx.Client(base_url=base, timeout=60, headers=headers or {}) as c:
        fp = c.get(f"/v1/maps/{map_id}/floorplan.geojson").json()
        walk = [shape(f["geometry"]) for f in fp["features"]
                if f["properties"]["kind"] == "walkable"][0].buffer(-0.3)  # fmt: skip
        x0, z0, x1, z1 = walk.bounds
        rng = random.Random(seed)

        def point() -> list[float]:
            while True:
                x, z = rng.uniform(x0, x1), rng.uniform(z0, z1)
                if walk.contains(Point(x, z)):
                    return [round(x, 3), 0.0, round(z, 3)]

        bodies, tried = [], 0
        while len(bodies) < n and tried < 5 * n:
            tried += 1
            body = json.dumps({"from": {"position": point()}, "to": {"position": point()}})
            if c.post(f"/v1/maps/{map_id}/route", content=body,
                      headers={"Content-Type": "application/json"}).status_code == 200:  # fmt: skip
                bodies.append(body.encode())
    return bodies, {"pairs": len(bodies), "tried": tried}


async def _route_load(host: str, port: int, path: str, bodies: list[bytes], rate: float,
                      seconds: float, connections: int, extra_headers: bytes) -> dict:  # fmt: skip
    """Open loop: request i is due at t0 + i/rate; a free connection sends it."""
    total = int(rate * seconds)
    queue: asyncio.Queue[int] = asyncio.Queue()
    lat: list[float] = []
    late: list[float] = []
    errors: list[str] = []
    t0 = time.perf_counter() + 0.5

    async def scheduler() -> None:
        for i in range(total):
            due = t0 + i / rate
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            queue.put_nowait(i)
        for _ in range(connections):
            queue.put_nowait(-1)

    async def conn() -> None:
        reader = writer = None
        while True:
            i = await queue.get()
            if i < 0:
                break
            due = t0 + i / rate
            body = bodies[i % len(bodies)]
            req = (f"POST {path} HTTP/1.1\r\nHost: {host}:{port}\r\n"
                   f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n").encode()  # fmt: skip
            req += extra_headers + b"\r\n" + body
            try:
                if writer is None:
                    reader, writer = await asyncio.open_connection(host, port)
                sent = time.perf_counter()
                late.append((sent - due) * 1e3)
                writer.write(req)
                await writer.drain()
                status_line = await asyncio.wait_for(reader.readline(), 30)
                status = int(status_line.split()[1])
                length = 0
                while True:
                    line = await reader.readline()
                    if line in (b"\r\n", b""):
                        break
                    k, _, v = line.decode("latin-1").partition(":")
                    if k.lower() == "content-length":
                        length = int(v)
                await reader.readexactly(length)
                done = time.perf_counter()
                if status == 200:
                    lat.append((done - due) * 1e3)
                else:
                    errors.append(f"HTTP {status}")
            except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError) as exc:
                errors.append(f"{type(exc).__name__}: {exc}")
                if writer is not None:
                    writer.close()
                reader = writer = None
        if writer is not None:
            writer.close()

    start = time.perf_counter()
    await asyncio.gather(scheduler(), *(conn() for _ in range(connections)))
    wall = time.perf_counter() - max(start, t0)
    return {
        "rate_asked_per_s": rate,
        "seconds": round(wall, 1),
        "requests": total,
        "answered": len(lat),
        "errors": len(errors),
        "error_samples": errors[:5],
        "rate_achieved_per_s": round(len(lat) / wall, 1),
        "latency_ms": summary(lat),
        "late_ms": summary(late),
        "connections": connections,
    }


def route_load(base: str, map_id: str, bodies: list[bytes], rate: float, seconds: float,
               connections: int = 64, headers: dict | None = None) -> dict:  # fmt: skip
    host, port = base.removeprefix("http://").split(":")
    extra = b"".join(f"{k}: {v}\r\n".encode() for k, v in (headers or {}).items())
    return asyncio.run(_route_load(host, int(port), f"/v1/maps/{map_id}/route", bodies, rate,
                                   seconds, connections, extra))  # fmt: skip


# --- the stack --------------------------------------------------------------------------


def query_photos(scene: Path) -> list[tuple[str, bytes, bool]]:
    qs = json.loads((scene / "ground_truth" / "queries.json").read_text())
    return [(q["name"], (scene / "queries" / q["name"]).read_bytes(), bool(q["positive"]))
            for q in qs]  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", type=Path, default=ROOT / "data" / "scenes" / "small-1")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--localize-s", type=float, default=60)
    ap.add_argument("--route-rate", type=float, default=500)
    ap.add_argument("--route-s", type=float, default=60)
    ap.add_argument("--keep", type=Path, default=None, help="INDOORNAV_HOME to keep/reuse")
    args = ap.parse_args()

    from contracts.settings import Settings
    from pipeline.scene.generate import generate

    generate(args.scene, seed=1, size="small")  # rendered once, reused
    home = args.keep or Path(tempfile.mkdtemp(prefix="bench-reliability-"))
    home.mkdir(parents=True, exist_ok=True)
    token = Settings().operator_token.get_secret_value()  # the embedded development one
    auth = {"Authorization": f"Bearer {token}"}
    results: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "note": "2-core machine shared with other work during the run; "
                            "client and server on the same machine (loopback)"},
        "scene": str(args.scene),
        "loadavg_at_start": [round(x, 2) for x in os.getloadavg()],
    }  # fmt: skip
    map_id = "bench-reliability"
    try:
        inherited = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
        with local_stack(home, inherited, "bench-rel@%h") as base:
            with httpx.Client(base_url=base, timeout=600, headers=auth) as client:
                m = client.get(f"/v1/maps/{map_id}")
                if m.status_code != 200 or not m.json()["current_version"]:
                    print("building the map through the queue ...", file=sys.stderr, flush=True)
                    j = wait_job(client, upload(client, args.scene, map_id), "build")
                    if j["state"] != "succeeded":
                        raise RuntimeError(f"build failed: {j['error']}")
                results["map"] = client.get(f"/v1/maps/{map_id}").json()["stats"]

            photos = query_photos(args.scene)
            print("localize: warm-up ...", file=sys.stderr, flush=True)
            localize_load(base, map_id, photos[:2], 1, 0.1)
            print(f"localize: {args.clients} clients for {args.localize_s:.0f} s ...",
                  file=sys.stderr, flush=True)  # fmt: skip
            results["localize"] = localize_load(base, map_id, photos, args.clients, args.localize_s)

            print("route: warm-up (pairs that route) ...", file=sys.stderr, flush=True)
            bodies, pairs = route_pairs(base, map_id)
            print(f"route: {args.route_rate:.0f}/s for {args.route_s:.0f} s ...", file=sys.stderr,
                  flush=True)  # fmt: skip
            results["route"] = {**route_load(base, map_id, bodies, args.route_rate, args.route_s),
                                "pairs": pairs}  # fmt: skip
    finally:
        if args.keep is None:
            shutil.rmtree(home, ignore_errors=True)

    results["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    L, R = results["localize"], results["route"]
    print(
        f"{'load (ms)':44} {'requests':>8} {'errors':>6} {'p50':>8} {'p95':>8} {'p99':>8} {'max':>8}"
    )
    for label, s in [
        (f"localize, {L['clients']} clients, {L['seconds']} s", L),
        (f"route, {R['rate_asked_per_s']:.0f}/s asked, {R['seconds']} s", R),
    ]:
        q = s["latency_ms"]
        print(f"{label:44} {s['requests']:>8} {s['errors']:>6} {q['p50']!s:>8} {q['p95']!s:>8} "
              f"{q['p99']!s:>8} {q['max']!s:>8}")  # fmt: skip
    print(f"localize: {L['throughput_per_s']} answers/s; found {L['found_ratio_positive']} of "
          f"positives, {L['found_ratio_negative']} of negatives")  # fmt: skip
    print(f"route: {R['rate_achieved_per_s']}/s achieved; sends late by p50 "
          f"{R['late_ms']['p50']} ms, p99 {R['late_ms']['p99']} ms")  # fmt: skip
    print(f"wrote {RESULTS}")
    return 0 if L["errors"] == 0 and R["errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
