"""Unit detection frames per second at 640×480 on one core.

Frames come from `sim.camera` (random views of the urban and cluttered worlds, six units,
random light, blur and noise). OpenCV runs with one thread (`cv2.setNumThreads(1)`), as
on a rover whose other core drives the daemon. The reference is OpenCV's bare ArUco search
(`ArucoDetector.detectMarkers` on the grey frame) in the same process: the figure says what
the pose solving, the colour fallback and the fusion cost on top of it.
Target: ≥ 15 frames per second (the full detector).
"""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np

from common import row
from planning.loaders import load_world
from rover.detect import Detector, DetectorConfig
from sim.camera import Conditions, Renderer, UnitShape, random_view


def _per_frame(fn, frames, repeat: int) -> float:
    """Median over `repeat` passes of the mean seconds per frame."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        times.append((time.perf_counter() - t0) / len(frames))
    return statistics.median(times)


def main(quick: bool = False) -> None:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        rng = np.random.default_rng(5)
        worlds = [load_world("urban"), load_world("cluttered")]
        shape = UnitShape()
        n = 8 if quick else 40
        frames, detectors = [], []
        for i in range(n):
            pose, units = random_view(worlds[i % 2], rng)
            frames.append(Renderer(worlds[i % 2], units, shape=shape).render(pose, Conditions.random(rng)).image)
            # the fleet's colour table: every unit of the view has its colour
            detectors.append(Detector(config=DetectorConfig(
                marker_offset_m=shape.marker_offset, colours={u.unit: u.colour for u in units if u.colour})))
        markers_only = Detector(config=DetectorConfig(marker_offset_m=shape.marker_offset))
        reference = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
        pairs = list(zip(detectors, frames))
        repeat = 3 if quick else 5
        bare = _per_frame(lambda f: reference.detectMarkers(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)), frames, repeat)
        t_markers = _per_frame(markers_only.detect, frames, repeat)
        t_full = _per_frame(lambda pair: pair[0].detect(pair[1]), pairs, repeat)
        print(f"detect: {n} rendered frames 640x480, one OpenCV thread, median of {repeat} passes")
        row("ArUco + PnP (markers only), ms/frame", t_markers * 1e3, "ms", reference=bare * 1e3)
        row("ArUco + PnP + colour fallback, ms/frame", t_full * 1e3, "ms", reference=bare * 1e3)
        row("frames per second, full detector", 1.0 / t_full, "fps", target=">= 15 fps")
    finally:
        cv2.setNumThreads(threads)


if __name__ == "__main__":
    import sys
    main(quick="--quick" in sys.argv)
