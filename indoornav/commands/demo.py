"""`indoornav demo`: a complete run on a rendered scene.

Renders the scene (the full one by default, `--size small` for a quick look; an existing
render is reused), starts what `indoornav serve` starts (Redis when none is configured, a
worker, the services), uploads the scene's photos and control points through the HTTP
API, follows the build job on the queue with visible progress, adds the scene's named
places as POIs, and prints the addresses of the mobile page and of the dashboard. It then
serves until Ctrl-C (`--no-serve` stops after the build).

A map already built from the same scene is reused (`--rebuild` builds it again).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="render a scene, build it through the queue, serve it")
    p.add_argument("--size", choices=["small", "full"], default="full")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--map", dest="map_id", default=None, help="map id (default demo-SIZE-SEED)")
    p.add_argument("--rebuild", action="store_true", help="build even if the map exists")
    p.add_argument("--no-serve", action="store_true", help="stop once the map is built")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_demo)


def _err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _bar(progress: float, width: int = 30) -> str:
    n = int(round(progress * width))
    return "[" + "#" * n + "." * (width - n) + f"] {progress * 100:5.1f}%"


def _follow(client, job_id: str) -> dict:
    """Print the job's stage, progress and new log lines until it ends."""
    seen = 0
    last = None
    printed: tuple[str, int] | None = None
    tty = sys.stderr.isatty()
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        for line in job["log"][seen:]:
            if tty and last is not None:
                sys.stderr.write("\r\033[K")
            _err(f"  {line}")
            last = None
        seen = len(job["log"])
        status = f"  {_bar(job['progress'])} {job['stage']}"
        if tty and status != last:
            sys.stderr.write("\r\033[K" + status)
            sys.stderr.flush()
            last = status
        elif not tty and (job["stage"], int(job["progress"] * 20)) != printed:
            # Without a terminal: a line per stage and per 5 % of progress.
            printed = (job["stage"], int(job["progress"] * 20))
            _err(status)
        if job["state"] in ("succeeded", "failed"):
            if tty:
                sys.stderr.write("\n")
            return job
        time.sleep(0.5)


def _upload(client, scene_dir: Path, map_id: str) -> str:
    photos = sorted((scene_dir / "images").glob("*.jpg"))
    files = [("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos]
    gcp = scene_dir / "ground_truth" / "gcp.csv"
    if gcp.exists():
        files.append(("gcp", ("gcp.csv", gcp.read_bytes(), "text/csv")))
    _err(f"demo: uploading {len(photos)} photos of {scene_dir} to map {map_id}")
    r = client.post(f"/v1/maps/{map_id}/photosets", files=files, data={"mode": "build"})
    if r.status_code != 202:
        from indoornav.cli import UserError

        raise UserError(f"upload refused ({r.status_code}): {r.text}")
    return r.json()["job_id"]


def _add_scene_pois(client, scene_dir: Path, map_id: str) -> list[str]:
    """Named places of the rendered scene (beside known furniture) as operator POIs."""
    from shapely.geometry import shape

    from pipeline.navigation.pois import scene_pois

    r = client.get(f"/v1/maps/{map_id}/floorplan.geojson")
    if r.status_code != 200:
        _err(f"demo: no floor plan, so no POIs ({r.json().get('detail')})")
        return []
    walkable = [
        shape(f["geometry"]) for f in r.json()["features"] if f["properties"]["kind"] == "walkable"
    ]
    if not walkable:
        return []
    boxes = json.loads((scene_dir / "ground_truth" / "boxes.json").read_text())
    images = json.loads((scene_dir / "ground_truth" / "images.json").read_text())
    first = images[0]["position"] if images else None
    pois = scene_pois(boxes, walkable[0], None if first is None else (first[0], first[2]))
    added = []
    for p in pois:
        if client.post(f"/v1/maps/{map_id}/pois", json=p).status_code == 201:
            added.append(p["id"])
    return added


def _demo(args) -> int:
    import httpx

    from contracts.settings import get_settings
    from indoornav.cli import UserError
    from indoornav.commands.serve import (
        Embedded,
        check_settings,
        dashboard_link,
        make_server,
        prepare,
    )
    from pipeline.scene.generate import generate

    check_settings()

    home = Path(os.environ.get("INDOORNAV_HOME", "./data"))
    scene_dir = home / "scenes" / f"{args.size}-{args.seed}"
    map_id = args.map_id or f"demo-{args.size}-{args.seed}"
    _err(f"demo: scene {scene_dir} (rendered once, then reused)")
    meta = generate(scene_dir, seed=args.seed, size=args.size)

    embedded = Embedded()
    server = None
    thread = None
    try:
        prepare(embedded, worker=True)
        server = make_server(args.host, args.port)
        thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
        thread.start()
        base = f"http://{args.host}:{args.port}"
        deadline = time.monotonic() + 30
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise UserError(f"the services could not start on {args.host}:{args.port}")
            time.sleep(0.1)

        # The demo uploads and adds POIs as the operator (who may do both).
        token = get_settings().operator_token.get_secret_value()
        auth = {"Authorization": f"Bearer {token}"}
        with httpx.Client(base_url=base, timeout=300, headers=auth) as client:
            current = client.get(f"/v1/maps/{map_id}")
            version = current.json().get("current_version") if current.status_code == 200 else None
            job = None
            if version and not args.rebuild:
                _err(f"demo: map {map_id} already has version {version}; reusing it (--rebuild)")
            else:
                job_id = _upload(client, scene_dir, map_id)
                _err(f"demo: build job {job_id} queued; dashboard: {base}/dashboard/jobs/{job_id}")
                job = _follow(client, job_id)
                if job["state"] != "succeeded":
                    raise UserError(f"the build failed: {job['error']}")
                version = job["result"]["version"]
            pois = _add_scene_pois(client, scene_dir, map_id)
            stats = client.get(f"/v1/maps/{map_id}").json()["stats"]

        summary = {
            "scene": str(scene_dir),
            "photos": meta["counts"]["images"],
            "map_id": map_id,
            "map_version": version,
            "job_id": None if job is None else job["job_id"],
            "stats": stats,
            "pois": pois,
            "mobile_url": f"{base}/app/?map={map_id}",
            "dashboard_url": dashboard_link(base, f"/dashboard/maps/{map_id}"),
            "api_docs_url": f"{base}/docs",
        }
        if args.json:
            print(json.dumps(summary), flush=True)
        else:
            print(
                f"map {map_id} version {version}: {stats.get('photos_registered')}/"
                f"{stats.get('photos_given')} photos registered, {stats.get('points')} points\n"
                f"mobile page: {summary['mobile_url']}\n"
                f"dashboard:   {summary['dashboard_url']}\n"
                f"API:         {summary['api_docs_url']}",
                flush=True,
            )
        if not args.no_serve:
            _err("demo: serving; Ctrl-C to stop")
            while thread.is_alive():
                thread.join(0.5)
    finally:
        if server is not None:
            server.should_exit = True
            if thread is not None:
                thread.join(10)
        embedded.stop()
    return 0
