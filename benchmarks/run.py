"""Run sightlink's benchmarks, print their figures and the summary table.

    python benchmarks/run.py                      # all of them, full size
    python benchmarks/run.py --quick              # smaller inputs, for a smoke run
    python benchmarks/run.py geometry relay       # only those topics
    python benchmarks/run.py --before OLD_TREE    # also the same benchmarks on another checkout

Each `bench_<topic>.py` has `main(quick: bool) -> None`. Figures are medians over repeats;
every ratio is reference time / our time (above 1: faster than the reference), the reference
run in the same process on the same input, so ratios stay comparable on a busy machine where
absolute times do not. The load average is printed with the figures.

At the end the summary table (target, and the figure now; with `--before`, the figure of the
other checkout beside it, measured by the same benchmark code in a subprocess whose
PYTHONPATH puts that checkout first).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
_MARK = "TABLE-JSON "


def _cell(r: dict | None) -> str:
    if r is None:
        return "—"
    text = r["value"]
    if r.get("ratio") is not None:
        text += f" ({r['ratio']:.1f}× {r['reference']})"
    return text


def _print_table(rows: list[dict], before: dict[str, dict] | None) -> None:
    from common import load

    print(f"Summary ({load()}; ratio = reference time / our time)\n")
    if before is None:
        print("| what | target | now |\n|---|---|---|")
        for r in rows:
            print(f"| {r['what']} | {r['target']} | {_cell(r)} |")
        return
    print("| what | target | before | after |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['what']} | {r['target']} | {_cell(before.get(r['what']))} | {_cell(r)} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("topics", nargs="*", help="topics to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="small inputs")
    parser.add_argument("--before", metavar="TREE", help="another checkout to measure the same way")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE))
    topics = args.topics or sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))
    before = None
    if args.before:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(pathlib.Path(args.before).resolve()), str(HERE)]))
        cmd = [sys.executable, str(HERE / "run.py"), *topics, "--json"] + (["--quick"] if args.quick else [])
        print(f"== before: {args.before} ==", flush=True)
        out = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
        for line in out.stdout.splitlines():
            if line.startswith(_MARK):
                before = {r["what"]: r for r in json.loads(line[len(_MARK):])}
            else:
                print("   ", line)
        before = before or {}
    import common

    for topic in topics:
        print(f"== {topic} ==", flush=True)
        t0 = time.perf_counter()
        try:
            importlib.import_module(f"bench_{topic}").main(quick=args.quick)
        except Exception as exc:  # one broken topic (a missing tool, an old checkout) is reported
            print(f"   failed: {type(exc).__name__}: {exc}")
        print(f"   ({time.perf_counter() - t0:.1f} s)\n", flush=True)
    if args.json:
        print(_MARK + json.dumps(common.TABLE), flush=True)
    else:
        _print_table(common.TABLE, before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
