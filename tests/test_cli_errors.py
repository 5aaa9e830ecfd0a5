"""The CLI words planning's structured errors in its own flags."""

from __future__ import annotations

from groundstation.args import explain
from planning.errors import BadParameter, SightlinkError, TooLarge


def test_bad_parameter_named_by_its_flag():
    assert explain(BadParameter("alpha", 0.0, "> 0")) == "--alpha must be > 0, got 0.0"
    assert explain(BadParameter("pl0_db", -1.0, "> 0 dB")).startswith("--pl0 must be > 0 dB")
    assert explain(BadParameter("step", -5.0, "a finite number > 0")).startswith("--grid must be")
    # a parameter the CLI has no flag for keeps planning's own words
    assert explain(BadParameter("d0", 0.0, "> 0")) == "d0 must be > 0, got 0.0"


def test_too_large_names_the_flag_that_lifts_it():
    msg = explain(TooLarge("memory", 3 * 2**30, 2**30, "bytes", parameter="max_bytes", hint="use a larger --grid"))
    assert msg.startswith("memory would be 3 GiB, over the limit of 1 GiB; use a larger --grid")
    assert msg.endswith("(or pass --max-memory 3 to allow it)")
    gib = explain(TooLarge("memory", 5.2, 4.0, "GiB", parameter="max_bytes"))
    assert "--max-memory 5.2" in gib
    nodes = explain(TooLarge("grid nodes", 353_000, 200_000, parameter="max_nodes"))
    assert nodes.endswith("(or pass --force to allow it)") and "353,000" in nodes and "200,000" in nodes
    other = explain(TooLarge("frames", 10, 5, parameter="max_frames"))
    assert other.endswith("(raise max_frames to allow it)")


def test_other_errors_keep_their_message():
    assert explain(SightlinkError("unit at (1, 2) is inside an obstacle")) == "unit at (1, 2) is inside an obstacle"


def test_an_unbounded_estimate_says_no_limit_allows_it():
    """A grid step of 1e-300 estimates infinite memory: no flag value to suggest, no overflow."""
    msg = explain(TooLarge("memory", float("inf"), 4 * 2**30, "bytes", parameter="max_bytes"))
    assert msg.startswith("memory would be inf GiB, over the limit of 4 GiB")
    assert msg.endswith("(--max-memory cannot allow it)")
