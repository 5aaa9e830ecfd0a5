"""Helpers for tests of systemd unit files: directives, `systemd-analyze security` exposure,
and running a process under a unit's own system call filter without systemd.

The filter is rebuilt from the unit's `SystemCallFilter=` lines exactly as systemd reads them
(the first line an allow-list, later `~` lines taking groups away, groups expanded with
`systemd-analyze syscall-filter`), with `SystemCallErrorNumber=` as the action for anything
else (without it: kill the process, as systemd does), and applied with libseccomp
(`pyseccomp`) in a small launcher that then executes the real command.
"""

from __future__ import annotations

import errno
import functools
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

HAVE_ANALYZE = shutil.which("systemd-analyze") is not None


def directives(unit: Path) -> dict[str, list[str]]:
    """Every `Key=value` of the unit, values in order (comments and sections dropped)."""
    out: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")) or "=" not in line:
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def for_this_machine(unit: Path, tmp: Path, script: str = "sightlink-rover") -> Path:
    """A copy whose ExecStart names this install's script (verify wants an existing file)."""
    exe = shutil.which(script) or str(Path(sys.executable).parent / script)
    copy = tmp / unit.name
    copy.write_text(unit.read_text().replace(f"/usr/local/bin/{script}", exe))
    return copy


def exposure(unit: Path) -> float:
    """`systemd-analyze security --offline=yes` overall exposure (0 best, 10 worst)."""
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                         capture_output=True, text=True, timeout=60)
    return float(re.search(r"Overall exposure level for \S+: ([\d.]+)", out.stdout).group(1))


def verify_errors(unit: Path) -> str:
    """What `systemd-analyze verify` says on stderr (it exits 0 on '... ignoring' warnings)."""
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    return out.stderr if out.returncode == 0 else out.stderr or f"exit {out.returncode}"


@functools.cache
def syscall_groups() -> dict[str, tuple[str, ...]]:
    """systemd's system call groups, as `systemd-analyze syscall-filter` lists them."""
    text = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True, text=True,
                          timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif current is not None and line.strip() and not line.strip().startswith("#"):
            current.append(line.strip())
    return {k: tuple(v) for k, v in groups.items()}


def expand(names: list[str], groups: dict[str, tuple[str, ...]] | None = None) -> set[str]:
    groups = syscall_groups() if groups is None else groups
    out: set[str] = set()
    for name in names:
        if name.startswith("@"):
            out |= expand(list(groups.get(name, ())), groups)
        else:
            out.add(name)
    return out


def allowed_syscalls(unit: Path) -> tuple[set[str], int | None]:
    """(allowed system calls, errno for the rest or None = kill) of the unit's filter."""
    d = directives(unit)
    lines = d.get("SystemCallFilter", [])
    if not lines or lines[0].startswith("~"):
        raise ValueError("these helpers handle an allow-list filter (first SystemCallFilter= without ~)")
    allowed = expand(lines[0].split())
    for line in lines[1:]:
        if line.startswith("~"):
            allowed -= expand(line[1:].split())
        else:
            allowed |= expand(line.split())
    number = d.get("SystemCallErrorNumber", [None])[-1]
    code = None if number is None else getattr(errno, number) if not number.isdigit() else int(number)
    # systemd lets these through whatever the filter, so the service can start at all
    allowed |= {"execve", "exit", "exit_group", "getrlimit", "rt_sigreturn", "sigreturn", "brk", "arch_prctl"}
    return allowed, code


_LAUNCHER = r"""
import json, os, sys
import pyseccomp as sc
spec = json.loads(sys.argv[1])
action = sc.KILL_PROCESS if spec["errno"] is None else sc.ERRNO(spec["errno"])
f = sc.SyscallFilter(action)
for name in spec["allowed"]:
    try:
        f.add_rule(sc.ALLOW, name)
    except Exception:
        pass  # not a system call of this architecture
f.load()
os.execv(spec["argv"][0], spec["argv"])
"""


def popen_under_filter(unit: Path, argv: list[str], **kwargs) -> subprocess.Popen:
    """Start `argv` (argv[0] a path) under `unit`'s system call filter."""
    allowed, code = allowed_syscalls(unit)
    spec = json.dumps({"allowed": sorted(allowed), "errno": code, "argv": argv})
    return subprocess.Popen([sys.executable, "-c", _LAUNCHER, spec], **kwargs)
