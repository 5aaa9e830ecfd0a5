"""Shared test set-up: make tests/helpers importable from every test folder; fixtures."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module", params=["numpy", "compiled"])
def kernel(request):
    """Runs a module's tests with each line-of-sight kernel (the compiled one for any size).

    Use with `pytestmark = pytest.mark.usefixtures("kernel")`; the compiled kernel is
    skipped when numba is not installed.
    """
    from planning import losgrid

    if request.param == "compiled" and not losgrid.available():
        pytest.skip("numba is not installed")
    saved = os.environ.get("SIGHTLINK_JIT")
    os.environ["SIGHTLINK_JIT"] = "0" if request.param == "numpy" else "1"
    yield request.param
    if saved is None:
        del os.environ["SIGHTLINK_JIT"]
    else:
        os.environ["SIGHTLINK_JIT"] = saved
