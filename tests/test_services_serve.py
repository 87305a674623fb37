"""`indoornav serve` with embedded defaults: it launches its own Redis and a worker, serves
every service behind one address, and stops what it started."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from indoornav.ports import free_port

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server not installed")
def test_serve_starts_everything_and_stops_it(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
    env["INDOORNAV_HOME"] = str(tmp_path)
    err = tmp_path / "serve.err"
    with open(err, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "indoornav", "serve", "--port", str(port)],
            cwd=ROOT, env=env, stderr=f, stdout=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, err.read_text()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, err.read_text()
            time.sleep(0.3)
        base = f"http://127.0.0.1:{port}"
        assert "operator dashboard" in httpx.get(base + "/dashboard/").text
        # The mobile client (web/) is served when it was built (scripts/setup.sh builds it).
        built = (ROOT / "web" / "dist" / "index.html").exists()
        assert httpx.get(base + "/app/").status_code == (200 if built else 503)
        assert httpx.get(base + "/v1/maps").json() == {"maps": []}
        text = err.read_text()
        redis_port = int(re.search(r"launched redis at redis://127.0.0.1:(\d+)", text)[1])
        assert "started a worker" in text
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    # What serve launched is gone with it.
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", redis_port), 1):
        pass
