"""deploy/sizing.py reads the mapping benchmark's `large` rows as well as build reports,
and fits the mapper's growth from the two largest sizes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))

import sizing  # noqa: E402


def _row(n: int, mapping_cpu: float) -> dict:
    cpu = {"features": 0.5 * n, "matching": 1.3 * n, "mapping": mapping_cpu}
    cpu["total"] = sum(cpu.values())
    return {
        "label": f"first {n}",
        "photos": n,
        "registered": n,
        "pairs_matched": 13 * n,
        "timings_s": {k: v / 1.6 for k, v in cpu.items()},
        "cpu_s": cpu,
    }


def test_sizing_fits_the_mapper_exponent_from_the_benchmarks_large_rows(tmp_path):
    # mapping CPU 0.2 * n^1.5: the fit over the two largest rows must give 1.5
    rows = [_row(n, 0.2 * n**1.5) for n in (150, 300, 600)]
    bench = tmp_path / "mapping.json"
    bench.write_text(json.dumps({"machine": {}, "large": {"scene": "x", "rows": rows}}))
    ms = sizing.load(bench)
    assert [m.photos for m in ms] == [150, 300, 600]
    assert ms[2].pairs == 7800 and ms[2].per_photo("features") == 0.5
    out = tmp_path / "sizing.json"
    assert sizing.main([str(bench), "--photos", "10000", "--out", str(out)]) == 0
    ext = json.loads(out.read_text())["extrapolation"][0]
    assert abs(ext["mapping_exponent"] - 1.5) < 1e-3
    # the mapper's CPU at 10,000 photos follows from the 600-photo row at that exponent
    want = 0.2 * 600**1.5 * (10_000 / 600) ** 1.5 / 3600
    assert abs(ext["mapper_cpu_h_one_model"] - round(want, 2)) < 0.011
    # matching is scaled per pair: 13 pairs a photo (window 8 + 5 retrieval) at 0.1 CPU s
    assert abs(ext["matching_cpu_h"] - round(1.3 * 10_000 / 3600, 2)) < 0.011


def test_sizing_still_reads_a_build_report(tmp_path):
    report = {
        "photos_given": 49,
        "pairs_matched": 796,
        "ray": {"cpus": 2},
        "timings_s": {"features": 10.0, "mapping": 5.0, "total": 15.0},
        "cpu_s": {"features": 24.0, "mapping": 15.0, "total": 39.0},
    }
    p = tmp_path / "report.json"
    p.write_text(json.dumps(report))
    (m,) = sizing.load(p)
    assert (m.photos, m.pairs, m.ray_cpus) == (49, 796, 2)
    assert m.per_photo("mapping") == 15.0 / 49
