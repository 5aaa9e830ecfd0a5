"""The processes of a simulated mission: start them, watch them, measure them, stop them.

`sightlink-sim demo` and `sightlink-sim mission` run every simulator and daemon as a separate
OS process, each in its own session (so a process and its children, e.g. gpsfake and its gpsd,
stop together), with stderr in a log file of its own. `Processes` keeps them: `spawn` starts
one, `died` names those that ended before they were told to, `sample` reads each one's CPU
time and peak resident memory from /proc (kept after the process has gone), and `stop` sends
SIGTERM group by group (daemons before the simulators they drive), then SIGKILL after a grace
period. Per sample: O(processes).
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

#: clock ticks per second of /proc/<pid>/stat's utime and stime
_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


#: the last ports handed out by this process, not handed out again: a port picked for a process
#: that has not yet listened on it (a gpsd that gpsfake is still starting) is free to bind, and
#: a second pick could otherwise coincide with it (the oldest are forgotten: long since bound)
_HANDED: dict[int, None] = {}
_HANDED_MOST = 2048
_HANDED_LOCK = threading.Lock()


def free_ports(n: int) -> list[int]:
    """`n` distinct TCP ports free on 127.0.0.1 now, below the kernel's ephemeral range, and
    none of the last `_HANDED_MOST` this process handed out.

    A port from that range (bind to 0) can be taken, between picking and listening, as the
    local end of some outgoing connection (every Zenoh and MAVLink client makes them), and a
    daemon started or restarted on it then cannot listen; ports below the range are handed
    out only on request. All `n` are held at once, so no two coincide.
    """
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    rng = random.Random()
    socks: list[socket.socket] = []
    with _HANDED_LOCK:
        try:
            for _ in range(50 * n + 1000):
                if len(socks) == n:
                    ports = [s.getsockname()[1] for s in socks]
                    _HANDED.update(dict.fromkeys(ports))
                    for old in list(_HANDED)[:max(0, len(_HANDED) - _HANDED_MOST)]:
                        del _HANDED[old]
                    return ports
                port = rng.randrange(max(1024, low - 12000), low)
                if port in _HANDED:
                    continue
                s = socket.socket()
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    s.close()
                    continue
                socks.append(s)
            raise RuntimeError("no free loopback ports below the ephemeral range")
        finally:
            for s in socks:
                s.close()


def free_port() -> int:
    return free_ports(1)[0]


@dataclass(frozen=True)
class Usage:
    """What a process (and its children that were waited for) used: CPU seconds, peak RSS."""

    name: str
    cpu_s: float
    max_rss_mb: float

    def to_json(self) -> dict:
        return {"name": self.name, "cpu_s": round(self.cpu_s, 3), "max_rss_mb": round(self.max_rss_mb, 1)}


def read_usage(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, peak RSS in MiB) of a running process from /proc; None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # the command name may hold spaces and parentheses
    cpu = (int(fields[11]) + int(fields[12]) + int(fields[13]) + int(fields[14])) / _TICKS
    peak = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")), 0)
    return cpu, peak / 1024.0


class Processes:
    """Named child processes with their logs in `directory`; see the module docstring."""

    def __init__(self, directory: str | os.PathLike, env: dict[str, str] | None = None) -> None:
        self.directory = Path(directory)
        self.env = env
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self._usage: dict[str, tuple[float, float]] = {}
        self._stopping: set[str] = set()
        self._killed: set[str] = set()

    def spawn(self, name: str, argv: Sequence[str], *, python: bool = True, stdout=subprocess.PIPE,
              pass_fds: Sequence[int] = (), cwd: str | None = None) -> subprocess.Popen:
        """Start `python -m argv...` (or `argv` itself with python=False) as `name`."""
        logf = open(self.directory / f"{name}.log", "w")
        command = [sys.executable, "-m", *argv] if python else list(argv)
        proc = subprocess.Popen(command, stdout=stdout, stderr=logf, text=True, start_new_session=True,
                                env=self.env, pass_fds=tuple(pass_fds), cwd=cwd)
        logf.close()
        self.procs.append((name, proc))
        return proc

    def forget(self, name: str) -> None:
        """Drop an ended process from the list (a start that failed and is tried again)."""
        self.procs = [(n, p) for n, p in self.procs if n != name or p.poll() is None]

    @property
    def killed(self) -> frozenset[str]:
        """Names ended on purpose with `kill`."""
        return frozenset(self._killed)

    def get(self, name: str) -> subprocess.Popen | None:
        return next((p for n, p in self.procs if n == name), None)

    def log_tail(self, name: str) -> str:
        """The last line `name` wrote to its log (for an error message)."""
        try:
            lines = (self.directory / f"{name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return "no log"
        return lines[-1] if lines else "no output"

    def died(self) -> list[str]:
        """Names of the processes that ended although nobody stopped them."""
        return [name for name, p in self.procs if p.poll() is not None and name not in self._stopping]

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """End `name` on purpose (a fault injected by a scenario): it does not count as died."""
        proc = self.get(name)
        if proc is not None and proc.poll() is None:
            self.sample()
            self._stopping.add(name)
            self._killed.add(name)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)

    def sample(self) -> None:
        """Read every running process's usage now (call it now and then: /proc forgets the dead)."""
        for name, proc in self.procs:
            if proc.poll() is None:
                got = read_usage(proc.pid)
                if got is not None:
                    self._usage[name] = got

    def usage(self, prefixes: Sequence[str] = ()) -> list[Usage]:
        """The last usage read of each process (whose name starts with one of `prefixes`)."""
        return [Usage(name, *self._usage.get(name, (0.0, 0.0))) for name, _ in self.procs
                if not prefixes or name.startswith(tuple(prefixes))]

    def stop(self, groups: Sequence[str | tuple[str, ...]] = (), grace_s: float = 10.0) -> None:
        """SIGTERM each group of names (by prefix or a tuple of prefixes, in order; then the rest),
        wait, then SIGUSR1 (a rover daemon writes every thread's stack to its log: where it hung)
        and SIGKILL."""
        self.sample()
        order = [[n for n, _ in self.procs if n.startswith(g)] for g in groups]
        named = {n for g in order for n in g}
        order.append([n for n, _ in self.procs if n not in named])
        for names in order:
            procs = [(n, p) for n, p in self.procs if n in names and p.poll() is None]
            for n, p in procs:
                self._stopping.add(n)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)  # the process and what it started
            for n, p in procs:
                try:
                    p.wait(timeout=grace_s)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p.pid, signal.SIGUSR1)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        p.wait(timeout=1.0)
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        for _, p in self.procs:
            if p.stdout:
                p.stdout.close()
