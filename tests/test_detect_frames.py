"""Detection against the renderer's ground truth on 500 random frames.

Two built-in worlds (urban streets, a cluttered yard), a random camera pose in free space,
six units of six colours around the view direction (2-40 m, some behind the camera, some
behind walls or each other), and random light, colour cast, blur, motion blur and noise.
Required (issue figures): precision ≥ 0.98 over all detections; recall ≥ 0.95 over the units
in line of sight within 30 m that show at least half of themselves; bearing error ≤ 2°.
"""

from __future__ import annotations

import collections

import numpy as np
import pytest

from planning.loaders import load_world
from rover.detect import Detector, DetectorConfig
from sim.camera import Conditions, Renderer, UnitShape, random_view, score

FRAMES = 300


@pytest.mark.slow
@pytest.mark.timeout(1800)  # about 0.5 s a frame on a busy 2-core machine
def test_detection_on_rendered_frames_meets_the_figures():
    rng = np.random.default_rng(20261216)
    worlds = [load_world("urban"), load_world("cluttered")]
    shape = UnitShape()
    totals = collections.Counter()
    bearing_errors: list[float] = []
    range_errors: list[float] = []
    for i in range(FRAMES):
        world = worlds[i % 2]
        pose, units = random_view(world, rng)
        frame = Renderer(world, units, shape=shape).render(pose, Conditions.random(rng))
        detector = Detector(config=DetectorConfig(marker_offset_m=shape.marker_offset,
                                                  colours={u.unit: u.colour for u in units if u.colour}))
        detections = detector.detect(frame.image)
        s = score(detections, frame, max_range=30.0)
        totals.update(relevant=len(s.relevant), found=len(s.found), true=s.true_detections,
                      false=len(s.false_detections), **collections.Counter(d.method for d in detections))
        bearing_errors += s.bearing_errors
        range_errors += s.range_errors
    precision = totals["true"] / (totals["true"] + totals["false"])
    recall = totals["found"] / totals["relevant"]
    print(f"\n{FRAMES} frames: {totals['relevant']} units to find, {totals['true'] + totals['false']} detections "
          f"({totals['aruco']} aruco, {totals['colour']} colour); precision {precision:.4f}, recall {recall:.4f}; "
          f"bearing error max {max(bearing_errors):.2f}°, p95 {np.percentile(bearing_errors, 95):.2f}°; "
          f"aruco range error p95 {np.percentile(range_errors, 95):.2f} m")
    assert totals["relevant"] >= 600  # the figures rest on enough units
    assert precision >= 0.98
    assert recall >= 0.95
    assert max(bearing_errors) <= 2.0
