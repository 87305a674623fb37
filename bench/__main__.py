"""`make bench`: every benchmark in turn (each prints its table and writes
bench/results/<name>.json). `python -m bench NAME...` runs only those."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ["scene", "mapping", "navigation", "floors", "localization", "services", "reliability"]


def main(argv: list[str]) -> int:
    names = argv or [n for n in ORDER if (HERE / f"bench_{n}.py").exists()]
    failed = []
    for name in names:
        print(f"\n=== bench_{name} ===", flush=True)
        if subprocess.call([sys.executable, str(HERE / f"bench_{name}.py")]) != 0:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
