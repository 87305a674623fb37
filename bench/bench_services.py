"""Services benchmark: /localize latency with 8 concurrent clients on the full scene, and
/route latency while a build job runs on the same machine.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_services.py \\
        [--scene data/scenes/full-1] [--bundle DIR] [--clients 8] [--queries 96]

What runs: a redis-server, one Celery worker and the gateway (uvicorn, its own process),
as `indoornav serve` starts them, on a local store in a temporary INDOORNAV_HOME. The map
of the full scene comes from `--bundle` (a bundle directory some earlier build left,
published into the store as is) or is built through the queue (upload + build job; its
wall time is reported too). Then:
- localize: a warm-up of 4 queries, then `--clients` threads send the scene's query
  photos (every variant, cycled) until `--queries` answers; latency is the HTTP round trip
  seen by the client; the server's own `elapsed_ms` is reported beside it;
- route: 300 routes between the scene's route cases (routes.json ends, both directions)
  on an idle machine, then routes sent 20 a second while a build job of the small scene
  runs through the same worker, until it finishes (at most 6000). `elapsed_ms` is the
  route query inside the service; the round trip adds HTTP and JSON.
- localize by processes (`--processes 1,2 --rounds 2`): the gateway restarted as 1 and as
  2 uvicorn worker processes behind one socket (each its own matcher pool), rounds
  alternated, each warmed up with parallel queries; throughput and latency per round and
  their medians (`localize_processes`). `--only-processes --keep HOME` runs only these on
  the map `bench-full` that HOME holds, keeping the file's other figures.
Percentiles are nearest-rank. Every figure is one run on a 2-core machine that other
work shared at the time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
from service_stack import local_stack, summary, upload, wait_job  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "services.json"


def bench_localize(client: httpx.Client, scene: Path, map_id: str, clients: int, total: int):
    queries = json.loads((scene / "ground_truth" / "queries.json").read_text())
    photos = [(q["name"], (scene / "queries" / q["name"]).read_bytes(), q) for q in queries]
    url = f"/v1/maps/{map_id}/localize"
    for name, data, _ in photos[:4]:  # warm-up: pools started, index loaded
        client.post(url, files={"image": (name, data, "image/jpeg")}).raise_for_status()
    lat, server, outcomes = [], [], []
    lock = threading.Lock()
    counter = iter(range(total))

    def run() -> None:
        with httpx.Client(base_url=str(client.base_url), timeout=120) as c:
            while True:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                name, data, q = photos[i % len(photos)]
                t0 = time.perf_counter()
                r = c.post(url, files={"image": (name, data, "image/jpeg")})
                ms = (time.perf_counter() - t0) * 1e3
                body = r.json()
                with lock:
                    lat.append(ms)
                    server.append(float(body.get("elapsed_ms", 0.0)))
                    outcomes.append((q["positive"], bool(body.get("found"))))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    pos = [f for p, f in outcomes if p]
    neg = [f for p, f in outcomes if not p]
    return {
        "clients": clients,
        "requests": len(lat),
        "wall_s": round(wall, 2),
        "throughput_per_s": round(len(lat) / wall, 2),
        "round_trip_ms": summary(lat),
        "server_elapsed_ms": summary(server),
        "found_ratio_positive": round(sum(pos) / len(pos), 3) if pos else None,
        "found_ratio_negative": round(sum(neg) / len(neg), 3) if neg else None,
    }


def route_cases(scene: Path) -> list[tuple[list[float], list[float]]]:
    cases = json.loads((scene / "ground_truth" / "routes.json").read_text())
    out = []
    for c in cases:
        out += [(c["from"], c["to"]), (c["to"], c["from"])]
    return out


def send_routes(
    client, map_id, cases, stop, limit, interval_s: float = 0.0
) -> tuple[list[float], list[float], int]:
    lat, server, refused = [], [], 0
    i = 0
    while i < limit and not stop():
        if interval_s:
            time.sleep(interval_s)
        a, b = cases[i % len(cases)]
        t0 = time.perf_counter()
        r = client.post(
            f"/v1/maps/{map_id}/route", json={"from": {"position": a}, "to": {"position": b}}
        )
        ms = (time.perf_counter() - t0) * 1e3
        if r.status_code == 200:
            lat.append(ms)
            server.append(r.json()["elapsed_ms"])
        else:
            refused += 1
            if refused == 1:  # say why once: a bench that measures nothing must show it
                print(f"  route refused: {r.status_code} {r.text[:300]}", file=sys.stderr)
        i += 1
    return lat, server, refused


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", type=Path, default=ROOT / "data" / "scenes" / "full-1")
    ap.add_argument("--load-scene", type=Path, default=ROOT / "data" / "scenes" / "small-1")
    ap.add_argument("--bundle", type=Path, default=None, help="publish this bundle instead")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--queries", type=int, default=96)
    ap.add_argument("--keep", type=Path, default=None, help="INDOORNAV_HOME to keep/reuse")
    ap.add_argument(
        "--processes",
        default="1,2",
        help="gateway process counts for the localise-throughput rounds ('' skips)",
    )
    ap.add_argument("--rounds", type=int, default=2, help="rounds over --processes, alternated")
    ap.add_argument(
        "--only-processes",
        action="store_true",
        help="only the throughput rounds (on the map --keep holds)",
    )
    args = ap.parse_args()

    from contracts import mapstore
    from contracts.storage import LocalStore

    home = args.keep or Path(tempfile.mkdtemp(prefix="bench-services-"))
    home.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "note": "2-core machine shared with other work during the run"},
        "scene": str(args.scene),
    }  # fmt: skip
    try:
        if args.only_processes:
            prev = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
            results = {**prev, "machine": results["machine"]}
            results["localize_processes"] = by_processes(home, args)
            RESULTS.write_text(json.dumps(results, indent=2))
            print_processes(results["localize_processes"])
            return 0
        with local_stack(home, dict(os.environ), "bench@%h") as base:
            from contracts.settings import Settings

            # The operator may upload, read jobs and maps (the embedded development token).
            token = Settings().operator_token.get_secret_value()
            client = httpx.Client(
                base_url=base, timeout=600, headers={"Authorization": f"Bearer {token}"}
            )
            map_id = "bench-full"
            store = LocalStore(home)
            if mapstore.current(store, map_id) is None:
                if args.bundle is not None:
                    bundle = args.bundle
                    if not (bundle / "nav" / "navmesh.npz").is_file():
                        # A bundle from build_map alone (the mapping benchmark keeps one): add
                        # its navigation as a build job would, in a copy, before publishing.
                        from pipeline.navigation.build import build_navigation

                        bundle = home / "work" / "bundle-with-nav"
                        shutil.rmtree(bundle, ignore_errors=True)
                        shutil.copytree(args.bundle, bundle)
                        build_navigation(bundle)
                    version = mapstore.publish(store, map_id, bundle)
                    results["map"] = {
                        "source": f"published bundle {args.bundle}",
                        "version": version,
                    }
                else:
                    t0 = time.perf_counter()
                    job = wait_job(client, upload(client, args.scene, map_id), "full build")
                    if job["state"] != "succeeded":
                        raise RuntimeError(f"full build failed: {job['error']}")
                    results["map"] = {
                        "source": "built through the queue",
                        "version": job["result"]["version"],
                        "upload_and_build_s": round(time.perf_counter() - t0, 1),
                        "summary": job["result"]["summary"],
                    }
            else:
                results["map"] = {"source": f"reused from {home}"}
            results["map"]["stats"] = client.get(f"/v1/maps/{map_id}").json()["stats"]

            print("localize ...", file=sys.stderr, flush=True)
            results["localize"] = bench_localize(
                client, args.scene, map_id, args.clients, args.queries
            )

            cases = route_cases(args.scene)
            print("route, idle ...", file=sys.stderr, flush=True)
            send_routes(client, map_id, cases, lambda: False, 20)  # warm-up: mesh loaded
            lat, server, refused = send_routes(client, map_id, cases, lambda: False, 300)
            results["route_idle"] = {"round_trip_ms": summary(lat), "server_elapsed_ms": summary(server),
                                     "refused": refused}  # fmt: skip

            print("route, during a build ...", file=sys.stderr, flush=True)
            job_id = upload(client, args.load_scene, "bench-load")
            while client.get(f"/v1/jobs/{job_id}").json()["stage"] in ("queued", "download"):
                time.sleep(0.2)  # start measuring once the build computes
            state: dict = {"done": False}
            stages: list[str] = []

            def watch() -> None:
                state["job"] = wait_job(client, job_id, "load build", stages=stages)
                state["done"] = True

            w = threading.Thread(target=watch)
            w.start()
            t0 = time.perf_counter()
            # Paced (20 a second), so the samples spread over every stage of the build.
            lat, server, refused = send_routes(
                client, map_id, cases, lambda: state["done"], 6000, interval_s=0.05
            )
            busy_s = time.perf_counter() - t0
            w.join()
            results["route_during_build"] = {
                "round_trip_ms": summary(lat),
                "server_elapsed_ms": summary(server),
                "refused": refused,
                "measured_for_s": round(busy_s, 1),
                "build_job_state": state["job"]["state"],
                "build_stages_seen": stages,
            }  # fmt: skip
        if args.processes:
            results["localize_processes"] = by_processes(home, args)
    finally:
        if args.keep is None:
            shutil.rmtree(home, ignore_errors=True)

    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    L, ri, rb = results["localize"], results["route_idle"], results["route_during_build"]
    rows = [
        (f"localize, {L['clients']} clients, round trip", L["round_trip_ms"]),
        ("localize, server elapsed_ms", L["server_elapsed_ms"]),
        ("route idle, round trip", ri["round_trip_ms"]),
        ("route idle, query in service", ri["server_elapsed_ms"]),
        ("route during build, round trip", rb["round_trip_ms"]),
        ("route during build, query in service", rb["server_elapsed_ms"]),
    ]
    print(f"{'measure (ms)':42} {'n':>5} {'p50':>9} {'p95':>9} {'p99':>9} {'max':>9}")
    for label, s in rows:
        print(f"{label:42} {s['n']:>5} {s['p50']!s:>9} {s['p95']!s:>9} {s['p99']!s:>9} "
              f"{s['max']!s:>9}")  # fmt: skip
    print(f"localize: {L['throughput_per_s']} answers/s, found {L['found_ratio_positive']} of "
          f"positives, {L['found_ratio_negative']} of negatives")  # fmt: skip
    if "localize_processes" in results:
        print_processes(results["localize_processes"])
    print(f"wrote {RESULTS}")
    return 0


def by_processes(home: Path, args) -> dict:
    """Localise throughput with the gateway as 1 or more processes behind one socket (the
    kernel spreads the clients' connections over them), each with its own matcher pool,
    on the map published in `home`. Rounds alternate the counts (1, 2, 1, 2, ...) so a
    change in the machine's load falls on both; each round starts its own stack, warms
    every process with a burst of parallel queries, then measures."""
    counts = [int(x) for x in args.processes.split(",") if x]
    rounds = []
    for k in range(args.rounds):
        for n in counts:
            load = [round(v, 2) for v in os.getloadavg()]
            print(f"localize, {n} gateway process(es), round {k + 1} ...", file=sys.stderr,
                  flush=True)  # fmt: skip
            with (
                local_stack(home, dict(os.environ), f"bench-p{n}@%h", processes=n,
                            worker=False) as base,
                httpx.Client(base_url=base, timeout=600) as client,
            ):  # fmt: skip
                # Warm-up: parallel queries reach every process (each loads the map and
                # starts its matchers on its first query).
                bench_localize(client, args.scene, "bench-full", max(8, 4 * n), 4 * 4 * n)
                row = bench_localize(client, args.scene, "bench-full", args.clients,
                                     args.queries)  # fmt: skip
            rounds.append({"processes": n, "round": k + 1, "load_average_start": load, **row})
    med = {}
    for n in counts:
        mine = [x for x in rounds if x["processes"] == n]
        med[str(n)] = {
            "throughput_per_s": round(statistics.median(x["throughput_per_s"] for x in mine), 2),
            "round_trip_p50_ms": round(statistics.median(x["round_trip_ms"]["p50"] for x in mine), 1),
        }  # fmt: skip
    return {"scene": str(args.scene), "clients": args.clients, "queries_per_round": args.queries,
            "cpus": os.cpu_count(), "rounds": rounds, "median": med}  # fmt: skip


def print_processes(P: dict) -> None:
    print(f"{'gateway processes':>18} {'round':>6} {'load':>6} {'answers/s':>10} "
          f"{'p50 ms':>8} {'p95 ms':>8} {'found+':>7}")  # fmt: skip
    for x in P["rounds"]:
        print(f"{x['processes']:>18} {x['round']:>6} {x['load_average_start'][0]:>6} "
              f"{x['throughput_per_s']:>10} {x['round_trip_ms']['p50']!s:>8} "
              f"{x['round_trip_ms']['p95']!s:>8} {x['found_ratio_positive']!s:>7}")  # fmt: skip
    for n, m in P["median"].items():
        print(f"median, {n} process(es): {m['throughput_per_s']} answers/s, "
              f"p50 {m['round_trip_p50_ms']} ms")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
