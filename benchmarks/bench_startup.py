"""Start-up of the command lines: whole-process wall-clock times and where the imports go.

Each figure is the median of alternated runs of a fresh interpreter; the reference is the
same interpreter doing nothing (`python -c pass`), run in the same loop, and the ratio is
reference time / our time (1.0 would mean the command costs nothing beyond the interpreter).
Targets: `sightlink-gs --help` <= 0.25 s, `sightlink-rover --help` <= 0.3 s and `sightlink-gs
relay-chain --map ...` end to end <= 0.35 s. `import rover.daemon` is what `sightlink-rover
--help` cost while the entry point was the daemon module. The rover daemon's start to ready is
measured apart: from its launch to its READY=1 on a notify socket of ours (what systemd waits
for), against a simulated vehicle already listening, median of a few starts. The import profile (`python -X importtime`) of the relay-chain run lists the
modules that cost most, cumulative.

    python benchmarks/bench_startup.py [--quick]
"""

from __future__ import annotations

import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import row  # noqa: E402


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _once(argv: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=_env(), cwd=ROOT)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed: {proc.stderr[-500:]}")
    return elapsed


def _profile(argv: list[str], top: int = 8) -> list[tuple[float, str]]:
    proc = subprocess.run([sys.executable, "-X", "importtime", *argv], capture_output=True, text=True,
                          env=_env(), cwd=ROOT)
    out = []
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        body = line[len("import time:"):]
        _self, cum, name = body.split("|", 2)
        if name.startswith("  "):  # only modules imported from the top (cumulative covers the rest)
            continue
        out.append((int(cum) / 1e6, name.strip()))
    return sorted(out, reverse=True)[:top]


def _rover_ready(tmp: pathlib.Path) -> float:
    """Seconds from launching `sightlink-rover` to its READY=1, against a sim vehicle."""
    import socket

    from planning.loaders import load_world
    from rover.config import config_text
    from sim.processes import free_port

    lat, lon = load_world("field").to_geo([(10.0, 10.0)])[0]
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},0",
                            "--listen", "tcp:127.0.0.1:0", "--sysid", "1"], cwd=ROOT, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"sightlink-bench-{os.getpid()}-{time.monotonic_ns()}"
    rx.bind("\0" + name)
    rx.settimeout(60)
    rover = None
    try:
        address = sim.stdout.readline().split()[-1]
        key = tmp / "master.key"
        if not key.exists():
            key.write_text(os.urandom(32).hex())
            key.chmod(0o600)
        cfg = tmp / "rover.toml"
        cfg.write_text(config_text(1, "demo", "field", address, key_file=str(key),
                                   listen=[f"tcp/127.0.0.1:{free_port()}"]))
        t0 = time.perf_counter()
        rover = subprocess.Popen([sys.executable, "-m", "rover.cli", "--config", str(cfg)], cwd=ROOT,
                                 env={**_env(), "NOTIFY_SOCKET": "@" + name}, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        while b"READY=1" not in rx.recv(4096):
            pass
        return time.perf_counter() - t0
    finally:
        rx.close()
        for proc in (rover, sim):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=20)


def main(quick: bool = False) -> None:
    repeat = 5 if quick else 15
    with tempfile.TemporaryDirectory() as tmp:
        cmap = os.path.join(tmp, "urban.npz")
        subprocess.run([sys.executable, "-m", "groundstation.cli", "relay-map", "urban", "--operator", "10,10",
                        "--relays", "5", "--grid", "8", "--save", cmap], check=True, capture_output=True,
                       env=_env(), cwd=ROOT)
        cases = {
            "python -c pass (reference)": ["-c", "pass"],
            "sightlink-gs --help": ["-m", "groundstation.cli", "--help"],
            "sightlink-sim --help": ["-m", "sim.cli", "--help"],
            "sightlink-rover --help": ["-m", "rover.cli", "--help"],
            "sightlink-unit --help": ["-m", "unit.daemon", "--help"],
            "import rover.daemon": ["-c", "import rover.daemon"],
            "sightlink-gs relay-chain --map (end to end)": ["-m", "groundstation.cli", "relay-chain", "--map", cmap,
                                                           "--unit", "150,100", "--relays", "3", "--json"],
        }
        times: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(repeat):  # alternate the cases so that load changes hit them all alike
            for name, argv in cases.items():
                times[name].append(_once(argv))
        med = {k: statistics.median(v) for k, v in times.items()}
        ref = med["python -c pass (reference)"]
        print(f"  whole-process wall clock, median of {repeat} alternated runs; ratio = reference / ours", flush=True)
        targets = {"sightlink-gs --help": "<= 0.25 s", "sightlink-rover --help": "<= 0.3 s",
                   "sightlink-gs relay-chain --map (end to end)": "<= 0.35 s"}
        for name, value in med.items():
            if name.endswith("(reference)"):
                row(name, value, "s")
            else:
                row(name, value, "s", reference=ref, target=targets.get(name))
        ready = [_rover_ready(pathlib.Path(tmp)) for _ in range(2 if quick else 5)]
        row("sightlink-rover start to READY=1 (sim vehicle)", statistics.median(ready), "s")
        print("  import profile of relay-chain --map (cumulative s, top-level imports):", flush=True)
        for t, name in _profile(cases["sightlink-gs relay-chain --map (end to end)"]):
            print(f"    {t:8.3f}  {name}", flush=True)
    try:
        print(f"  load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    except OSError:
        pass


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
