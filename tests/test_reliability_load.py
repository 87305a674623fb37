"""The reliability benchmark's load, short, so that CI runs it (issue 9): /localize with
concurrent clients and /route at a fixed rate over many connections, on the shared stack
and its small map, with zero errors. The full runs (60 s each) are
bench/bench_reliability.py's."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_reliability as bench  # noqa: E402

ARTIFACTS = Path(__file__).parent / "artifacts"


def test_short_load_has_no_errors(svc_stack, svc_built_map, small_scene):
    base, m = svc_stack.base_url, svc_built_map["map_id"]
    photos = bench.query_photos(small_scene)
    loc = bench.localize_load(base, m, photos, clients=3, seconds=8)
    assert loc["errors"] == 0, loc["error_samples"]
    assert loc["requests"] >= 3 and loc["found_ratio_positive"] > 0.5, loc
    bodies, pairs = bench.route_pairs(base, m, n=40)
    assert pairs["pairs"] >= 20, pairs
    # Concurrent routes over 32 connections: before the route service used a map's
    # navigation one request at a time, this crashed the gateway (GEOS, SIGSEGV).
    route = bench.route_load(base, m, bodies, rate=200, seconds=4, connections=32)
    assert route["errors"] == 0, route["error_samples"]
    assert route["answered"] == route["requests"] == 800
    assert route["latency_ms"]["p99"] is not None
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "load_short.json").write_text(
        json.dumps({"localize": loc, "route": route}, indent=1)
    )
