"""Cost per photo of each build stage, measured from real build reports, and the cluster a
10,000-photo mall needs by extrapolation (deploy/README.md quotes its output).

    python deploy/sizing.py REPORT.json [REPORT.json ...] [--photos 10000] [--cores 64]
    python deploy/sizing.py bench/results/mapping.json      # its `large` rows

A report is a published version's report.json (pipeline/mapping/build.py writes it): per
stage, wall seconds and CPU seconds (the driver's, every thread, plus its Ray tasks'). The
mapping benchmark's results (bench/bench_mapping.py) count as one report per row of its
`large` part: 150, 300 and 600 photos of one building, built one after another. CPU
seconds are what is extrapolated: on a shared machine wall time says more about the
neighbours than about the build.

The model:
- features, retrieval, matching and the localisation index scale with the photo count
  (pairs per photo are bounded: a capture-order window plus k retrieval partners), and
  run as Ray tasks, so they divide by the cluster's cores;
- the mapper (incremental SfM with its bundle adjustments) runs in one process on the
  driver: it grows faster than linearly, t = a * n^b, with b fitted from the two largest
  reports of different sizes (or given with --mapping-exponent when only one exists);
  its threads use the driver host's cores only.
Writes bench/results/deploy_sizing.json.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run as a script from anywhere: pipeline is importable
PARALLEL = ("features", "retrieval", "matching", "localization_index", "bundle")
SERIAL = ("mapping", "merging", "georeferencing")


@dataclass
class Measured:
    source: str
    photos: int
    registered: int | None
    pairs: int
    ray_cpus: int
    wall_s: dict[str, float]
    cpu_s: dict[str, float]

    def per_photo(self, stage: str) -> float:
        return self.cpu_s.get(stage, 0.0) / self.photos


def load(path: Path) -> list[Measured]:
    """The measurements in `path`: a build report (one), or the mapping benchmark's results
    (one per row of its `large` part)."""
    r = json.loads(path.read_text())
    if "large" in r and "rows" in r["large"]:
        return [_bench_row(path, row) for row in r["large"]["rows"]]
    return [_report(path, r)]


def _bench_row(path: Path, row: dict) -> Measured:
    return Measured(
        source=f"{path}: large, {row['label']}",
        photos=int(row["photos"]),
        registered=row.get("registered"),
        pairs=int(row.get("pairs_matched", 0)),
        ray_cpus=0,
        wall_s={k: float(v) for k, v in row["timings_s"].items()},
        cpu_s={k: float(v) for k, v in row["cpu_s"].items()},
    )


def _report(path: Path, r: dict) -> Measured:
    if "mall" in r:  # tests/artifacts/deploy_cluster_report.json wraps the report
        r = r["mall"]["report"]
    if not r.get("cpu_s"):
        raise SystemExit(f"{path}: no cpu_s (a report from before CPU times were recorded)")
    stats = path.with_name("stats.json")
    reg = json.loads(stats.read_text())["photos_registered"] if stats.exists() else None
    return Measured(
        source=str(path),
        photos=int(r["photos_given"]),
        registered=reg,
        pairs=int(r.get("pairs_matched", 0)),
        ray_cpus=int(r.get("ray", {}).get("cpus", 0)),
        wall_s={k: float(v) for k, v in r["timings_s"].items()},
        cpu_s={k: float(v) for k, v in r["cpu_s"].items()},
    )


def median_by_size(ms: list[Measured]) -> dict[int, Measured]:
    """Reports of the same photo count folded into one: the median of each stage."""
    out: dict[int, Measured] = {}
    for n in sorted({m.photos for m in ms}):
        group = [m for m in ms if m.photos == n]
        stages = {k for m in group for k in m.cpu_s}
        out[n] = Measured(
            source=f"median of {len(group)}",
            photos=n,
            registered=None,
            pairs=int(statistics.median(m.pairs for m in group)),
            ray_cpus=group[0].ray_cpus,
            wall_s={k: statistics.median(m.wall_s.get(k, 0.0) for m in group) for k in stages},
            cpu_s={k: statistics.median(m.cpu_s.get(k, 0.0) for m in group) for k in stages},
        )
    return out


def extrapolate(
    ms: list[Measured], photos: int, cores: int, driver_cores: int, exponent: float | None
) -> dict:
    sizes = median_by_size(ms)
    big = sizes[max(sizes)]
    if exponent is None:
        if len(sizes) < 2:
            raise SystemExit("one report size only: give --mapping-exponent")
        (n1, m1), (n2, m2) = sorted(sizes.items())[-2:]
        t1, t2 = (sum(m.cpu_s.get(s, 0.0) for s in SERIAL) for m in (m1, m2))
        exponent = math.log(t2 / t1) / math.log(n2 / n1)
    serial_big = sum(big.cpu_s.get(s, 0.0) for s in SERIAL)
    scale = photos / big.photos
    # A small set's capture-order window is cut short at its ends; a mall's photos each
    # get the whole window plus k retrieval partners, so matching is scaled per pair.
    from pipeline.mapping.pairs import PairOptions

    po = PairOptions()
    pairs_per_photo = max(big.pairs / big.photos, po.window + po.retrieval_k)
    match_cpu = big.cpu_s.get("matching", 0.0) / max(1, big.pairs) * pairs_per_photo * photos
    par_cpu = sum(big.cpu_s.get(s, 0.0) for s in PARALLEL if s != "matching") * scale
    par_cpu += match_cpu
    ser_cpu = serial_big * scale**exponent
    # Ray tasks divide over every core of the cluster. The mapper's threads use the driver
    # host only, and only partly (bundle adjustment is threaded, registration and
    # triangulation much less): its wall time lies between CPU / driver cores and CPU.
    out = {
        "photos": photos,
        "cores": cores,
        "driver_cores": driver_cores,
        "mapping_exponent": round(exponent, 3),
        "pairs_per_photo": round(pairs_per_photo, 1),
        "matching_cpu_h": round(match_cpu / 3600, 2),
        "parallel_cpu_h": round(par_cpu / 3600, 2),
        "wall_h_parallel_stages": round(par_cpu / cores / 3600, 2),
        "mapper_cpu_h_one_model": round(ser_cpu / 3600, 2),
        "wall_h_mapper_one_model": [
            round(ser_cpu / driver_cores / 3600, 2),
            round(ser_cpu / 3600, 2),
        ],
    }
    # The same mall split into areas mapped as separate jobs on separate worker hosts.
    for parts in (4, 8):
        per = serial_big * (photos / parts / big.photos) ** exponent
        out[f"mapper_cpu_h_{parts}_areas"] = round(per * parts / 3600, 2)
        out[f"wall_h_mapper_{parts}_areas"] = [
            round(per / driver_cores / 3600, 2),
            round(per / 3600, 2),
        ]
    return out


def wall_exponent(paths: list[Path]) -> dict:
    """The mapper's exponent from wall times alone (reports without CPU times, or runs on
    a loaded machine): each run's mapping wall time is divided by its matching wall time
    per pair, a stage whose CPU cost per pair is constant (0.102 s, +-1% over four runs),
    so it gauges how much of the machine the run had. Medians per photo count, then
    b = log(ratio of medians) / log(ratio of photo counts) of the two largest sizes."""
    per_size: dict[int, list[float]] = {}
    for path in paths:
        r = json.loads(path.read_text())
        if "mall" in r:
            r = r["mall"]["report"]
        t = r["timings_s"]
        gauge = t["matching"] / r["pairs_matched"]
        mapper = t["mapping"] + t.get("merging", 0.0)
        per_size.setdefault(int(r["photos_given"]), []).append(mapper / gauge)
    if len(per_size) < 2:
        raise SystemExit("--wall-reports needs reports of two photo counts")
    (n1, v1), (n2, v2) = sorted(per_size.items())[-2:]
    m1, m2 = statistics.median(v1), statistics.median(v2)
    return {
        "sizes": [n1, n2],
        "runs": [len(v1), len(v2)],
        "normalised_mapper": [round(m1, 1), round(m2, 1)],
        "exponent": round(math.log(m2 / m1) / math.log(n2 / n1), 3),
        "exponent_range": [
            round(math.log(min(v2) / max(v1)) / math.log(n2 / n1), 3),
            round(math.log(max(v2) / min(v1)) / math.log(n2 / n1), 3),
        ],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", type=Path)
    ap.add_argument("--photos", type=int, default=10_000)
    ap.add_argument("--cores", type=int, default=64, help="Ray CPUs of the cluster")
    ap.add_argument("--driver-cores", type=int, default=16, help="cores of a worker host")
    ap.add_argument(
        "--mapping-exponent",
        type=float,
        nargs="*",
        default=None,
        help="the mapper's growth n^b (fitted when reports of two sizes are given)",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "deploy_sizing.json")
    ap.add_argument(
        "--wall-reports",
        type=Path,
        nargs="*",
        default=[],
        help="reports of two sizes to fit the mapper's exponent from load-normalised wall times",
    )
    args = ap.parse_args(argv)
    ms = [m for p in args.reports for m in load(p)]
    fitted = wall_exponent(args.wall_reports) if args.wall_reports else None
    if fitted:
        print(f"mapper exponent from wall times: {fitted}")
    stages = [
        s for s in (*PARALLEL[:3], *SERIAL[:2], *PARALLEL[3:]) if any(s in m.cpu_s for m in ms)
    ]
    head = f"{'stage':<20}" + "".join(f"{m.photos:>10} ph" for m in ms)
    print("CPU seconds per photo")
    print(head)
    for s in [*stages, "total"]:
        print(f"{s:<20}" + "".join(f"{m.per_photo(s):>13.3f}" for m in ms))
    print(f"{'pairs per photo':<20}" + "".join(f"{m.pairs / m.photos:>13.1f}" for m in ms))
    print(
        f"{'wall s per photo':<20}" + "".join(f"{m.wall_s['total'] / m.photos:>13.3f}" for m in ms)
    )
    exts = [
        extrapolate(ms, args.photos, args.cores, args.driver_cores, b)
        for b in (args.mapping_exponent or [None])
    ]
    for ext in exts:
        print(f"\nextrapolated to {args.photos} photos, {args.cores} Ray cores:")
        for k, v in ext.items():
            print(f"  {k:<28} {v}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "measured": [
                    {
                        **asdict(m),
                        "cpu_s_per_photo": {
                            s: round(m.per_photo(s), 4) for s in [*stages, "total"]
                        },
                    }
                    for m in ms
                ],
                "extrapolation": exts,
                "mapper_exponent_from_wall_times": fitted,
                "note": "CPU seconds from build reports; 2-core machine shared with other work",
            },
            indent=2,
        )
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
