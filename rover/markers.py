"""The units' markers as a camera resolves them: their default size, and how far a camera can
be trusted with them (a module of its own, so that the configuration imports no geometry)."""

from __future__ import annotations

__all__ = ["DEFAULT_MARKER_SIZE_M", "MARKER_MIN_PX", "marker_range_m"]

#: side of the black square of a unit's marker, metres, when nothing says otherwise
DEFAULT_MARKER_SIZE_M = 0.4
#: pixels a marker's side must span, facing the camera, for the detector to be trusted with it
MARKER_MIN_PX = 16.0


def marker_range_m(fx_px: float, marker_size_m: float, min_px: float = MARKER_MIN_PX) -> float:
    """The distance (metres) at which a marker of side `marker_size_m` facing a pinhole camera of
    focal length `fx_px` spans `min_px` pixels: fx · size / min_px."""
    return fx_px * marker_size_m / min_px
