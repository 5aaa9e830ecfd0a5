"""Optional dependencies: which install profile brings which module.

`pip install sightlink` is what a rover and a unit run; the ground station's planners and
pictures, the camera, the simulator and its recordings come with extras (pyproject.toml).
A command that needs a module its installation lacks says which extra to install, in one
line, instead of a traceback. O(1) per lookup.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from planning.errors import SightlinkError

#: top-level module -> the extra that installs it
EXTRA_OF: dict[str, str] = {
    "cv2": "camera",
    "networkx": "gs",
    "matplotlib": "gs",
    "numba": "gs",
    "llvmlite": "gs",
    "yaml": "gs",
    "simpy": "sim",
    "mcap": "sim",
}


def missing_message(exc: ModuleNotFoundError, what: str | None = None) -> str | None:
    """The one line for a missing optional module, or None when `exc` is not one of them."""
    top = (exc.name or "").split(".")[0]
    extra = EXTRA_OF.get(top)
    if extra is None:
        return None
    need = f"{what} needs" if what else "this needs"
    return f"{need} {top}, which this installation lacks: pip install 'sightlink[{extra}]'"


def need(module: str, what: str) -> ModuleType:
    """Import `module` or raise SightlinkError naming the extra that brings it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        message = missing_message(exc, what)
        if message is None:
            raise
        raise SightlinkError(message) from None
