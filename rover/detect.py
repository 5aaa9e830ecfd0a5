"""Camera detection of units: ArUco markers (bearing and range), HSV colour as the fallback.

Problem: a rover must know which units it sees and in which direction, from the frames of
a forward camera (the line-of-sight sensor of the dissertation's deployment, §3.8.4). Each
unit carries a marker board: ArUco markers whose id is the unit id (dictionary DICT_4X4_50
unless configured), and a painted post of the unit's colour.

- ArUco: `cv2.aruco.ArucoDetector` finds markers; `cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`
  gives each marker's pose from its side length and the camera intrinsics. The unit's axis
  lies `marker_offset_m` behind the marker's plane (half the board's width for a box of
  boards; 0 for a flat sign); several markers of one unit (two faces of a box) are averaged.
  A small square has two nearly equally good poses (IPPE's mirror ambiguity); the faces of
  one box, or the unit's colour blob when there is one, pick the pose that fits.
- Colour (the dissertation's method, bearing only): saturated pixels (HSV floors), a
  morphological closing and opening, connected blobs; within a blob, the pixels of each
  configured colour (`COLOURS`, hue ranges) form parts, and the largest upright, strongly
  saturated part of a unit's colour is that unit; its centroid column gives the bearing.
  A unit found by its marker is not reported again by colour.

Frame: the camera looks along +z, x right, y down (OpenCV). The bearing is the horizontal
angle from the optical axis to the unit, **positive to the left** (counter-clockwise seen
from above, as an ENU yaw: a unit's world yaw is the camera's yaw plus its bearing). The
range is horizontal (the camera is level), metres. Points are undistorted first.

Complexity: O(pixels) per frame (ArUco's adaptive thresholds and contour search, one HSV
conversion, one threshold and one labelling for all colours), plus O(markers) PnP solves.

Camera intrinsics come from a YAML file in OpenCV's calibration format (what
`cv::FileStorage` writes and OpenCV's calibration sample produces: `camera_matrix`,
`distortion_coefficients`, `image_width`, `image_height`), or the default: a 640×480
pinhole with fx = fy = 530 px, principal point at the image centre, no distortion (≈ the
62° horizontal field of view of a Raspberry Pi camera module v2). Intrinsics are scaled to
the size of the frame when it differs from the calibrated size.

`main(argv)` is `sightlink-rover detect IMAGE [--camera CAMERA.yaml] [--marker-size M]
[--json]`; frames from a V4L2 camera on the rover come through `FrameSource`
(`cv2.VideoCapture`), and `CameraSightings` turns detections into the rover's seen units.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from planning.errors import SightlinkError
from rover.markers import DEFAULT_MARKER_SIZE_M, marker_range_m

log = logging.getLogger(__name__)

DEFAULT_DICTIONARY = "DICT_4X4_50"

#: named colours: (hue ranges in OpenCV's 0..179 scale); saturation and value floors apply to all
COLOURS: dict[str, tuple[tuple[int, int], ...]] = {
    "red": ((0, 9), (168, 179)),
    "yellow": ((18, 42), ),
    "green": ((46, 76), ),
    "cyan": ((79, 100), ),
    "blue": ((101, 128), ),
    "magenta": ((136, 166), ),
}


# --------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics of a calibrated camera at `width` × `height` pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(math.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise SightlinkError("camera intrinsics must be finite with fx, fy > 0")
        if self.width <= 0 or self.height <= 0:
            raise SightlinkError(f"camera image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def default(cls, width: int = 640, height: int = 480) -> "CameraModel":
        """The documented default: 640×480, fx = fy = 530 px, centred, no distortion (scaled to the size)."""
        f = 530.0 * width / 640.0
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "CameraModel":
        """Read OpenCV's calibration YAML (`camera_matrix`, `distortion_coefficients`, image size)."""
        p = os.fspath(path)
        if not os.path.isfile(p):
            raise SightlinkError(f"cannot read camera file {p}: no such file")
        try:
            fs = cv2.FileStorage(p, cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # a parse error surfaces as either
            raise SightlinkError(f"{p}: not an OpenCV calibration file ({_cv_message(exc)})") from None
        try:
            if not fs.isOpened():
                raise SightlinkError(f"{p}: not an OpenCV calibration file")
            matrix = fs.getNode("camera_matrix").mat()
            if matrix is None or matrix.shape != (3, 3):
                raise SightlinkError(f"{p}: camera_matrix: expected a 3x3 !!opencv-matrix")
            dist_node = fs.getNode("distortion_coefficients")
            dist = dist_node.mat() if not dist_node.empty() else np.zeros(5)
            if dist is None or dist.size not in (4, 5, 8, 12, 14):
                raise SightlinkError(f"{p}: distortion_coefficients: expected 4, 5, 8, 12 or 14 values")
            width = int(fs.getNode("image_width").real() or 0)
            height = int(fs.getNode("image_height").real() or 0)
            if width <= 0 or height <= 0:
                raise SightlinkError(f"{p}: image_width and image_height are required")
        finally:
            fs.release()
        try:
            return cls(width, height, float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]),
                       float(matrix[1, 2]), tuple(float(v) for v in dist.ravel()))
        except SightlinkError as exc:
            raise SightlinkError(f"{p}: {exc}") from None

    def to_yaml(self, path: str | os.PathLike) -> None:
        """Write the intrinsics in OpenCV's calibration format."""
        fs = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", self.width)
        fs.write("image_height", self.height)
        fs.write("camera_matrix", self.matrix)
        fs.write("distortion_coefficients", np.asarray(self.distortion, dtype=float).reshape(1, -1))
        fs.release()

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same camera at another resolution (same field of view)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return CameraModel(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                           (self.cy + 0.5) * sy - 0.5, self.distortion)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=float)

    def marker_range_m(self, marker_size_m: float) -> float:
        """Where a marker of this side still spans `rover.markers.MARKER_MIN_PX` pixels facing the camera."""
        return marker_range_m(self.fx, marker_size_m)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan2(self.width / 2.0, self.fx))

    def bearings(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bearing (degrees, positive left) of pixels (u, v), after undistortion."""
        pts = np.column_stack([np.asarray(u, float).ravel(), np.asarray(v, float).ravel()]).reshape(-1, 1, 2)
        if not pts.size:
            return np.zeros(0)
        norm = cv2.undistortPoints(pts, self.matrix, self.dist).reshape(-1, 2)
        return np.degrees(np.arctan2(-norm[:, 0], 1.0))


# --------------------------------------------------------------------------- detections
@dataclass(frozen=True)
class Detection:
    """One unit seen in a frame. `method` is "aruco" or "colour"; `range_m` None for colour.

    `corners` are pixel corners: the marker's four (clockwise from its top-left), or the
    colour blob's bounding box.
    """

    unit: int
    method: str
    bearing_deg: float
    range_m: float | None
    corners: tuple[tuple[float, float], ...]

    def to_json(self) -> dict:
        return {"unit": self.unit, "method": self.method, "bearing_deg": round(self.bearing_deg, 3),
                "range_m": None if self.range_m is None else round(self.range_m, 3),
                "corners": [[round(x, 1), round(y, 1)] for x, y in self.corners]}


@dataclass(frozen=True)
class DetectorConfig:
    """What the detector looks for. `colours` maps unit id → colour name (see COLOURS).

    `min_saturation`/`min_value` are HSV floors (0..255) for colour pixels; a colour blob
    needs `min_blob_px` pixels, a median saturation of `min_blob_saturation`, and must be at
    least `min_aspect` times taller than wide (a post stands upright).
    """

    marker_size_m: float = DEFAULT_MARKER_SIZE_M
    marker_offset_m: float = 0.0
    dictionary: str = DEFAULT_DICTIONARY
    colours: Mapping[int, str] = field(default_factory=dict)
    min_saturation: int = 110
    min_value: int = 40
    min_blob_px: int = 24
    min_aspect: float = 1.2
    min_blob_saturation: int = 150

    def __post_init__(self) -> None:
        if not (math.isfinite(self.marker_size_m) and self.marker_size_m > 0):
            raise SightlinkError(f"marker size must be a positive number of metres, got {self.marker_size_m!r}")
        if not (math.isfinite(self.marker_offset_m) and self.marker_offset_m >= 0):
            raise SightlinkError(f"marker offset must be >= 0 metres, got {self.marker_offset_m!r}")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise SightlinkError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        for unit, name in self.colours.items():
            if name not in COLOURS:
                raise SightlinkError(f"unit {unit}: unknown colour {name!r} (known: {', '.join(COLOURS)})")
        if len(set(self.colours.values())) != len(self.colours):
            raise SightlinkError("two units share a colour; a colour must name one unit")


class Detector:
    """Finds units in BGR frames; `detect(frame)` → detections, nearest first. Reusable, not thread-safe."""

    def __init__(self, camera: CameraModel | None = None, config: DetectorConfig | None = None) -> None:
        self.camera = camera or CameraModel.default()
        self.config = config or DetectorConfig()
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.config.dictionary))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._aruco = cv2.aruco.ArucoDetector(dictionary, params)
        s = self.config.marker_size_m / 2.0
        # IPPE_SQUARE's model points: top-left, top-right, bottom-right, bottom-left, z = 0
        self._model = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], dtype=np.float64)
        self._kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
        self._cameras: dict[tuple[int, int], CameraModel] = {}

    def camera_for(self, frame: np.ndarray) -> CameraModel:
        h, w = frame.shape[:2]
        if (w, h) not in self._cameras:
            self._cameras[(w, h)] = self.camera.scaled(w, h)
        return self._cameras[(w, h)]

    def detect(self, frame: np.ndarray) -> list[Detection]:
        if frame is None or frame.ndim not in (2, 3) or frame.size == 0:
            raise SightlinkError("not an image")
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        camera = self.camera_for(frame)
        colour = {d.unit: d for d in self._colour(frame, camera)} if self.config.colours else {}
        found = self._markers(frame, camera, {u: d.bearing_deg for u, d in colour.items()})
        seen = {d.unit for d in found}
        found += [d for u, d in colour.items() if u not in seen]
        return sorted(found, key=lambda d: (d.range_m is None, d.range_m or 0.0, d.unit))

    # ------------------------------------------------------------- ArUco
    def _markers(self, frame: np.ndarray, camera: CameraModel, hints: Mapping[int, float]) -> list[Detection]:
        """Marker detections; `hints` are colour bearings of units, to settle ambiguous poses."""
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self._aruco.detectMarkers(gray)
        if ids is None:
            return []
        by_unit: dict[int, list[tuple[list[np.ndarray], np.ndarray]]] = {}
        for quad, marker_id in zip(corners, ids.ravel()):
            quad = quad.reshape(4, 2).astype(np.float64)
            axes = self._axes(quad, camera, prune=int(marker_id) not in hints)
            if axes:
                by_unit.setdefault(int(marker_id), []).append((axes, quad))
        out = []
        for unit, markers in by_unit.items():
            centre = _consistent_axis([axes for axes, _ in markers], hints.get(unit))
            quad = max((q for _, q in markers), key=lambda q: cv2.contourArea(q.astype(np.float32)))
            x, _, z = centre
            out.append(Detection(unit, "aruco", math.degrees(math.atan2(-x, z)), float(math.hypot(x, z)),
                                 tuple((float(a), float(b)) for a, b in quad)))
        return out

    def _axes(self, quad: np.ndarray, camera: CameraModel, prune: bool = True) -> list[np.ndarray]:
        """Candidate positions (camera frame) of the unit's axis behind one marker.

        A small or distant square has two poses that fit its corners almost equally well
        (IPPE's mirror ambiguity about the line of sight); they put the axis on either side
        of the ray. With `prune`, when the fit prefers one clearly (reprojection error 3×
        smaller) only it is kept; otherwise both are candidates, for `_consistent_axis` to
        settle (the fit's preference is often wrong for squares of a few dozen pixels, so a
        colour hint, when there is one, outranks it).
        """
        try:
            n, rvecs, tvecs, errors = cv2.solvePnPGeneric(self._model, quad, camera.matrix, camera.dist,
                                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error:
            return []
        candidates = []
        for rvec, tvec, err in zip(rvecs[:n], tvecs[:n], np.ravel(errors)[:n]):
            rot, _ = cv2.Rodrigues(rvec)
            # the marker's +z points out of its face, towards the camera; the axis is behind it
            axis = tvec.ravel() - rot[:, 2] * self.config.marker_offset_m
            if axis[2] > 0 and np.isfinite(axis).all():
                candidates.append((float(err), axis))
        candidates.sort(key=lambda c: c[0])
        if prune and len(candidates) == 2 and candidates[0][0] * 3 < candidates[1][0]:
            candidates = candidates[:1]
        return [axis for _, axis in candidates]

    # ------------------------------------------------------------- colour
    def _colour(self, frame: np.ndarray, camera: CameraModel) -> list[Detection]:
        """One pass for every colour: saturated, bright enough pixels → blobs; inside each
        blob, the pixels of each configured colour → parts (two posts side by side are two
        parts); the largest upright, strongly coloured part of a unit's colour is the unit."""
        cfg = self.config
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, (0, cfg.min_saturation, cfg.min_value), (179, 255, 255))
        # close first (noise punches holes in a small blob), then drop isolated pixels
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        best: dict[int, tuple[int, float, float, tuple]] = {}  # unit → (area, u, v, box)
        units_of = {name: unit for unit, name in cfg.colours.items()}
        for k in range(1, n):
            x, y, w, h, area = stats[k]
            if area < cfg.min_blob_px:
                continue
            blob = labels[y:y + h, x:x + w] == k
            roi = hsv[y:y + h, x:x + w]
            parts = []  # (area, name, u, v, box) of every colour, configured or not
            for name, ranges in COLOURS.items():
                part = blob & _in_hues(roi[..., 0], ranges)
                count = np.count_nonzero(part)
                if count < cfg.min_blob_px or count < 0.2 * area:
                    continue
                part = cv2.morphologyEx(part.astype(np.uint8), cv2.MORPH_CLOSE, self._kernel) & blob
                m, plabels, pstats, pcentroids = cv2.connectedComponentsWithStats(part.astype(np.uint8), connectivity=8)
                for j in range(1, m):
                    px, py, pw, ph, parea = pstats[j]
                    if parea < cfg.min_blob_px or ph < cfg.min_aspect * pw:
                        continue
                    # noise lends dark grey pixels a random saturation; paint is strongly coloured
                    if np.median(roi[..., 1][plabels == j]) < cfg.min_blob_saturation:
                        continue
                    u, v = pcentroids[j]
                    parts.append((int(parea), name, x + u, y + v, (x + px, y + py, pw, ph)))
            # two posts side by side are two parts; a part that shares its columns with a
            # larger part of another hue is that post's shaded side under a colour cast
            kept: list[tuple] = []
            for part in sorted(parts, key=lambda p: -p[0]):
                bx, _, bw, _ = part[4]
                if any(min(bx + bw, kx + kw) - max(bx, kx) > 0.5 * min(bw, kw) for *_, (kx, _, kw, _) in kept):
                    continue
                kept.append(part)
            for parea, name, u, v, box in kept:
                unit = units_of.get(name)
                if unit is not None and (unit not in best or parea > best[unit][0]):
                    best[unit] = (parea, u, v, box)
        out = []
        for unit, (_, u, v, (bx, by, bw, bh)) in best.items():
            bearing = float(camera.bearings([u], [v])[0])
            corners = ((float(bx), float(by)), (float(bx + bw), float(by)), (float(bx + bw), float(by + bh)),
                       (float(bx), float(by + bh)))
            out.append(Detection(unit, "colour", bearing, None, corners))
        return out


def _in_hues(hue: np.ndarray, ranges: tuple[tuple[int, int], ...]) -> np.ndarray:
    out = np.zeros(hue.shape, bool)
    for lo, hi in ranges:
        out |= (hue >= lo) & (hue <= hi)
    return out


def _consistent_axis(markers: Sequence[Sequence[np.ndarray]], hint_deg: float | None = None) -> np.ndarray:
    """One axis position from the candidates of each marker of a unit.

    Each choice of one candidate per marker costs the spread of the chosen positions (faces
    of one box agree on its axis) plus, with a colour bearing `hint_deg` of the same unit
    (its post's centroid lies on the axis), the squared sideways distance between each
    chosen position and that bearing's ray. The cheapest choice is averaged. A lone
    ambiguous marker without a hint gives the mean of its two candidates, which lies on its
    line of sight. O(2^markers), markers ≤ 4.
    """
    if len(markers) == 1 and hint_deg is None:
        return np.mean(markers[0], axis=0)
    ray = None
    if hint_deg is not None:
        b = math.radians(hint_deg)
        ray = np.array([-math.sin(b), math.cos(b)])  # (x, z) direction of the hinted bearing
    best, best_cost = None, math.inf
    for choice in itertools.product(*markers):
        pts = np.asarray(choice)
        cost = float(((pts - pts.mean(axis=0)) ** 2).sum())
        if ray is not None:
            xz = pts[:, [0, 2]]
            cost += float(((xz[:, 0] * ray[1] - xz[:, 1] * ray[0]) ** 2).sum())
        if cost < best_cost:
            best, best_cost = pts.mean(axis=0), cost
    return best


# --------------------------------------------------------------------------- frames and sightings
class FrameSource:
    """The newest frame of a camera (`cv2.VideoCapture`: a V4L2 device such as /dev/video0,
    an index, or a file), read by a thread so that detection never waits for exposure.

    `latest()` returns (frame, monotonic time) or None; `frames` counts frames read and
    `failures` failed reads (a camera that vanishes is reopened after `reopen_s`).
    """

    def __init__(self, device: str | int = "/dev/video0", width: int = 640, height: int = 480,
                 reopen_s: float = 2.0) -> None:
        self.device, self.width, self.height, self.reopen_s = device, width, height, reopen_s
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self.frames = 0
        self.failures = 0

    def __enter__(self) -> "FrameSource":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        self.join(5.0)

    def join(self, timeout: float) -> None:
        """Wait up to `timeout` s for the reading thread (a read blocked on a stalled stream may
        outlast it: the thread is a daemon and dies with the process)."""
        self._thread.join(timeout=max(0.0, timeout))

    def stop(self) -> None:
        """Ask the reading thread to stop (it ends after its current read)."""
        self._stop.set()

    def latest(self) -> tuple[np.ndarray, float] | None:
        with self._lock:
            return self._latest

    def _run(self) -> None:
        while not self._stop.is_set():
            cap = cv2.VideoCapture(self.device)
            if not cap.isOpened():
                self.failures += 1
                log.warning("camera %s did not open; retrying in %.0f s", self.device, self.reopen_s)
                self._stop.wait(self.reopen_s)
                continue
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            while not self._stop.is_set():
                ok, frame = cap.read()
                if not ok:
                    self.failures += 1
                    log.warning("camera %s stopped delivering frames", self.device)
                    break
                self.frames += 1
                with self._lock:
                    self._latest = (frame, time.monotonic())
            cap.release()
            self._stop.wait(self.reopen_s)


@dataclass(frozen=True)
class CameraSighting:
    """The last time a unit was seen, where (bearing, degrees left of the optical axis), how."""

    unit: int
    bearing_deg: float
    range_m: float | None
    method: str
    time: float


class CameraSightings:
    """Detections over time → the units the rover currently sees. Pure: times are passed in.

    A unit counts as seen for `hold_s` seconds after its last detection, so a frame or two
    without it (blur, a passing occluder) does not flap the rover's `seen_units`;
    `seen_units(now)` is what `rover.sensing.seen_from_geometry` takes as `camera_units`.
    """

    def __init__(self, hold_s: float = 1.0) -> None:
        self.hold_s = hold_s
        self._last: dict[int, CameraSighting] = {}

    def update(self, detections: Sequence[Detection], now: float) -> None:
        for d in detections:
            self._last[d.unit] = CameraSighting(d.unit, d.bearing_deg, d.range_m, d.method, now)

    def current(self, now: float) -> dict[int, CameraSighting]:
        for unit in [u for u, s in self._last.items() if now - s.time > self.hold_s]:
            del self._last[unit]
        return dict(sorted(self._last.items()))

    def seen_units(self, now: float) -> tuple[int, ...]:
        return tuple(self.current(now))


def world_yaw_deg(camera_yaw_deg: float, bearing_deg: float) -> float:
    """The ENU yaw (degrees, [0, 360)) of a sighting: the camera's yaw plus the bearing."""
    return (camera_yaw_deg + bearing_deg) % 360.0


# --------------------------------------------------------------------------- CLI
def _colour_map(text: str) -> dict[int, str]:
    out: dict[int, str] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        unit, sep, name = item.partition("=")
        if not sep or not unit.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected UNIT=COLOUR pairs like 1=red,2=yellow, got {item!r}")
        out[int(unit)] = name.strip().lower()
    return out


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _cv_message(exc: BaseException) -> str:
    cause = exc.__cause__ or exc.__context__ or exc
    return (str(cause).strip().splitlines() or ["OpenCV error"])[-1][:160]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def main(argv: Sequence[str] | None = None) -> int:
    """`sightlink-rover detect IMAGE [--camera CAMERA.yaml] [--marker-size M] [--json]`."""
    parser = _Parser(prog="sightlink-rover detect", description="Detect units (ArUco markers, colours) in one image.")
    parser.add_argument("image", help="a picture (PNG, JPEG, ...): a photo or a rendering")
    parser.add_argument("--camera", help="camera intrinsics, OpenCV calibration YAML "
                                         "(default: 640x480, fx = fy = 530 px, centred, no distortion)")
    parser.add_argument("--marker-size", type=_positive_float, default=DEFAULT_MARKER_SIZE_M,
                        help=f"side of a marker's black square, metres (default {DEFAULT_MARKER_SIZE_M})")
    parser.add_argument("--marker-offset", type=float, default=0.0,
                        help="distance from the marker's plane back to the unit's axis, metres (default 0)")
    parser.add_argument("--dictionary", default=DEFAULT_DICTIONARY, help=f"ArUco dictionary (default {DEFAULT_DICTIONARY})")
    parser.add_argument("--colours", type=_colour_map, default={},
                        help="colour fallback: UNIT=COLOUR pairs, e.g. 1=red,2=yellow "
                             f"(colours: {', '.join(COLOURS)}; default none)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        camera = CameraModel.from_yaml(args.camera) if args.camera else CameraModel.default()
        detector = Detector(camera, DetectorConfig(marker_size_m=args.marker_size, marker_offset_m=args.marker_offset,
                                                   dictionary=args.dictionary, colours=args.colours))
        if not os.path.isfile(args.image):
            raise SightlinkError(f"cannot read image {args.image}: no such file")
        frame = cv2.imread(args.image, cv2.IMREAD_COLOR)
        if frame is None:
            raise SightlinkError(f"cannot read image {args.image}: not a picture OpenCV can decode")
        detections = detector.detect(frame)
    except SightlinkError as exc:
        print(f"sightlink-rover detect: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"detections": [d.to_json() for d in detections]}))
    else:
        if not detections:
            print("no units detected")
        for d in detections:
            rng = "-" if d.range_m is None else f"{d.range_m:.2f} m"
            print(f"unit {d.unit:5d}  {d.method:6s}  bearing {d.bearing_deg:+7.2f}°  range {rng}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
