"""Write scripts/aarch64-wheels.txt: how each runtime dependency of a rover installs on a Pi.

A rover is a Raspberry Pi (aarch64, Raspberry Pi OS Bookworm: glibc 2.36, CPython 3.11). Every
package `pip install 'sightlink[camera]'` pulls in must come as an aarch64 wheel for CPython
3.11 (or abi3), or be pure Python; nothing may need a compiler on the vehicle. This script asks
pip once, with the network:

    python scripts/aarch64_wheels.py [--from DIR]

`pip download --platform manylinux2014_aarch64 --platform manylinux_2_28_aarch64 ...
--python-version 3.11 --only-binary=:all:` for the wheels (manylinux2014 alone is not enough:
numpy 2.4, scipy 1.17, shapely 2.2 and eclipse-zenoh 1.x publish aarch64 wheels tagged
manylinux_2_24..2_28 only), then the source distribution of what has no wheel, checked to
hold no compiled code. `--from DIR` reads an earlier download instead. tests/test_install.py
checks the list offline against the installed dependency tree.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "scripts" / "aarch64-wheels.txt"
PLATFORMS = ["manylinux2014_aarch64", "manylinux_2_28_aarch64", "manylinux_2_34_aarch64"]
#: published as source only; checked below to be pure Python
SOURCE_ONLY = ["gpsd-py3"]
COMPILED = (".c", ".cc", ".cpp", ".pyx", ".rs", ".f", ".f90")


def requirements() -> list[str]:
    """The base dependencies and the camera extra, from pyproject.toml."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"]) + list(project["optional-dependencies"]["camera"])
    return [r for r in reqs if not any(r.lower().startswith(s) for s in SOURCE_ONLY)]


def download(where: Path) -> None:
    platforms = [a for p in PLATFORMS for a in ("--platform", p)]
    subprocess.run([sys.executable, "-m", "pip", "download", "-q", *platforms, "--python-version", "3.11",
                    "--only-binary=:all:", "-d", str(where / "wheels"), *requirements()], check=True)
    subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--no-binary=:all:",
                    "-d", str(where / "sdist"), *SOURCE_ONLY], check=True)


def lines(where: Path) -> list[str]:
    out = []
    for wheel in sorted((where / "wheels").glob("*.whl")):
        name, version, *_ = wheel.name.split("-")
        out.append(f"{name.lower().replace('_', '-')} {version} {wheel.name}")
    for sdist in sorted((where / "sdist").glob("*.tar.gz")):
        with tarfile.open(sdist) as tar:
            members = tar.getnames()
            setup = next((m for m in members if m.endswith("/setup.py")), None)
            text = tar.extractfile(setup).read().decode() if setup else ""
        if any(m.endswith(COMPILED) for m in members) or "ext_modules" in text:
            raise SystemExit(f"{sdist.name}: holds compiled code, so it needs a wheel for aarch64")
        name, version = sdist.name[: -len(".tar.gz")].rsplit("-", 1)
        out.append(f"{name.lower().replace('_', '-')} {version} pure-python-sdist:{sdist.name}")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="source", type=Path, help="a directory from an earlier download")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        where = args.source or Path(tmp)
        if args.source is None:
            download(where)
        body = lines(where)
    OUT.write_text("# distribution version how-it-installs-on-aarch64/cp311 (scripts/aarch64_wheels.py)\n"
                   + "\n".join(body) + "\n")
    print(f"{OUT}: {len(body)} distributions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
