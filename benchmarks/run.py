"""Run sightlink's benchmarks and print their figures.

    python benchmarks/run.py            # all of them, full size
    python benchmarks/run.py --quick    # smaller inputs, for a smoke run
    python benchmarks/run.py geometry   # only benchmarks/bench_geometry.py

Each `bench_<topic>.py` has `main(quick: bool) -> None` and prints its figures beside a
reference implementation run in the same process, as ratios, so the numbers stay
comparable across machines.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("topics", nargs="*", help="topics to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="small inputs")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    topics = args.topics or sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))
    for topic in topics:
        print(f"== {topic} ==", flush=True)
        t0 = time.perf_counter()
        importlib.import_module(f"bench_{topic}").main(quick=args.quick)
        print(f"   ({time.perf_counter() - t0:.1f} s)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
