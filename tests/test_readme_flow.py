"""The README's flow as a new user runs it: `indoornav build` of the small scene with its
GCPs, then `indoornav serve`, then a route with its instruction photos and minimap. A map
built by the command line is the same bundle, in the same store layout, as one built
through the queue: navigation built, photos stored where instruction images are read."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from conftest import free_port

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server not installed"),
]

ROOT = Path(__file__).resolve().parents[1]


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
    return {**env, "INDOORNAV_HOME": str(home), "RAY_AUTH_MODE": "disabled"}


def test_cli_build_then_serve_routes_with_photos(small_scene, tmp_path):
    env = _env(tmp_path / "home")
    gcp = small_scene / "ground_truth" / "gcp.csv"
    cmd = [sys.executable, "-m", "indoornav", "build", str(small_scene / "images"),
           "--map", "lib", "--gcp", str(gcp), "--json"]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    built = json.loads(done.stdout)
    assert built["version"] == "0001" and built["metric"] is True
    assert built["navigation"]["available"] is not False, built["navigation"]

    port, err = free_port(), tmp_path / "serve.err"
    with open(err, "wb") as f:
        serve = subprocess.Popen(
            [sys.executable, "-m", "indoornav", "serve", "--port", str(port)],
            cwd=ROOT, env=env, stderr=f, stdout=subprocess.DEVNULL,
        )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert serve.poll() is None, err.read_text()
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, err.read_text()
            time.sleep(0.3)

        cases = json.loads((small_scene / "ground_truth" / "routes.json").read_text())
        case = max(cases, key=lambda c: c["length_m"])  # the longest: several turns
        body = {"from": {"position": case["from"]}, "to": {"position": case["to"]}}
        r = httpx.post(f"{base}/v1/maps/lib/route", json=body, timeout=60)
        assert r.status_code == 200, r.text
        route = r.json()
        assert route["map_version"] == "0001"
        urls = [i["image_url"] for i in route["instructions"] if i.get("image_url")]
        assert len(urls) >= 2, route["instructions"]
        for url in urls:
            img = httpx.get(base + url, timeout=60)
            assert img.status_code == 200, (url, img.text)
            assert img.headers["content-type"] == "image/jpeg"
            assert img.content[:2] == b"\xff\xd8"
        mini = httpx.get(base + route["minimap_url"], timeout=60)
        assert mini.status_code == 200, mini.text
        assert mini.headers["content-type"] == "image/png"
        assert mini.content[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.wait(30)
