"""What a rover's camera sees: a renderer of units, walls, ground and sky, with ground truth.

Problem: the detector (`rover.detect`) must be measured against frames whose truth is known
exactly — which units are visible, at which bearing and range — under noise, blur and
changing light. This renderer draws the view of a level pinhole camera (`CameraModel`,
without lens distortion) at a rover's pose in a `planning.world.World`:

- obstacles are walls: the world's obstacle polygons extruded to `wall_height`;
- a unit is a post of its colour (a cylinder, `UnitLook.post_radius`, from the ground to
  `board_bottom`) under a square box whose four vertical faces each carry the unit's ArUco
  marker (id = unit id) on a white board;
- the ground is a textured plane, the sky a pale gradient.

Method: every structure is vertical and the camera is level, so one horizontal ray per image
column finds, exactly, what each column sees (ray–segment tests for walls and box faces,
ray–circle for posts; with the ray's forward component 1 the ray parameter is the depth
z); rows follow from z and the heights, and a per-pixel depth test composes the layers. The
faces are textured per pixel from (position along the face, height), which is exact
perspective for vertical planes. The camera height must lie within the box's span (as by
default) so that no horizontal face is visible, and at or below `wall_height` so that a
nearer wall always hides a farther one. Frames are drawn at `supersample`× the resolution
and reduced with area averaging (anti-aliased edges), then lit (gain, colour cast, a
shading gradient), blurred (Gaussian, motion) and given sensor noise.

Ground truth per unit (`UnitTruth`): the true bearing (degrees, positive left of the
optical axis) and horizontal range from the camera to the unit's axis, whether it is in
line of sight (`planning.visibility.visible_pairs` from the camera to the axis), whether
its whole silhouette lies inside the image, and the fraction of its pixels that are not
hidden by walls or other units.

Complexity: O(W·(E + U)) ray tests and O(W·H·(U + 1)) pixel work per frame for W × H
pixels (supersampled), E wall edges and U units.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from planning.visibility import visible_pairs
from planning.world import World
from rover.detect import COLOURS, DEFAULT_DICTIONARY, DEFAULT_MARKER_SIZE_M, CameraModel

#: OpenCV hue (0..179) each named colour is painted with
PAINT_HUE = {"red": 178, "yellow": 28, "green": 63, "cyan": 90, "blue": 113, "magenta": 152}
assert set(PAINT_HUE) == set(COLOURS)


@dataclass(frozen=True)
class UnitLook:
    """A unit in the scene: position (world metres), its colour (a name of
    `rover.detect.COLOURS`, or None for an unpainted grey post) and the yaw of its box."""

    unit: int
    x: float
    y: float
    colour: str | None = None
    yaw: float = 0.0


@dataclass(frozen=True)
class UnitShape:
    """Sizes of every unit, metres: post radius and height (the box sits on it), the box's
    side, the marker's black square on each face."""

    post_radius: float = 0.15
    board_bottom: float = 0.7
    board_width: float = 0.5
    marker_size: float = DEFAULT_MARKER_SIZE_M

    @property
    def board_top(self) -> float:
        return self.board_bottom + self.board_width

    @property
    def marker_offset(self) -> float:
        """From a face's plane to the unit's axis: what `DetectorConfig.marker_offset_m` should be."""
        return self.board_width / 2


@dataclass(frozen=True)
class Pose:
    """Camera position (world metres), yaw (ENU radians: 0 east, counter-clockwise), height."""

    x: float
    y: float
    yaw: float
    height: float = 0.95


@dataclass(frozen=True)
class Conditions:
    """Picture conditions: overall gain, colour cast (B, G, R multipliers), sun yaw (for
    shading), Gaussian blur sigma and horizontal motion blur length (pixels), noise sigma
    (grey levels), and the seed of the noise."""

    gain: float = 1.0
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sun_yaw: float = 0.8
    blur_sigma: float = 0.0
    motion_px: int = 0
    noise_sigma: float = 2.0
    seed: int = 0

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Conditions":
        """Daylight to dusk, sharp to blurred, clean to noisy."""
        return cls(gain=float(rng.uniform(0.45, 1.35)), cast=tuple(float(c) for c in rng.uniform(0.85, 1.15, 3)),
                   sun_yaw=float(rng.uniform(0, 2 * math.pi)),
                   blur_sigma=float(rng.choice([0.0, rng.uniform(0.3, 1.2)])),
                   motion_px=int(rng.choice([0, 0, 3, 5])), noise_sigma=float(rng.uniform(1.0, 7.0)),
                   seed=int(rng.integers(2**31)))


@dataclass(frozen=True)
class UnitTruth:
    unit: int
    bearing_deg: float
    range_m: float
    line_of_sight: bool
    in_view: bool
    visible_fraction: float


@dataclass(frozen=True)
class Rendering:
    image: np.ndarray  # H × W × 3 BGR uint8
    truth: tuple[UnitTruth, ...]

    def of(self, unit: int) -> UnitTruth | None:
        return next((t for t in self.truth if t.unit == unit), None)


class Renderer:
    """Renders `units` in `world` as seen by `camera`; `render(pose, conditions)` → Rendering."""

    def __init__(self, world: World, units: Sequence[UnitLook], camera: CameraModel | None = None,
                 shape: UnitShape = UnitShape(), wall_height: float = 3.0, supersample: int = 2,
                 dictionary: str = DEFAULT_DICTIONARY) -> None:
        self.world = world
        self.units = tuple(units)
        self.camera = camera or CameraModel.default()
        self.shape = shape
        self.wall_height = wall_height
        self.ss = int(supersample)
        self._cam = self.camera.scaled(self.camera.width * self.ss, self.camera.height * self.ss)
        owner = world.obstacle_edge_owner
        self._walls = world.edges[owner >= 0]  # (E, 2, 2), obstacle interior on the left
        self._faces = _faces(self.units, shape)  # (U, 4, 2, 2), viewer-left → right from outside
        self._dictionary = dictionary
        rng = np.random.default_rng(12345)
        self._wall_tex = cv2.GaussianBlur(rng.normal(0, 1, (256, 256)).astype(np.float32), (0, 0), 1.5)
        self._ground_tex = cv2.GaussianBlur(rng.normal(0, 1, (256, 256)).astype(np.float32), (0, 0), 2.0)
        self._rows = np.arange(self._cam.height, dtype=np.float64)[:, None]

    @functools.cached_property
    def _board_textures(self) -> dict[int, np.ndarray]:
        """Each unit's face: a white board with its marker's black square centred on it (grey levels)."""
        out = {}
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self._dictionary))
        side = 240
        marker_px = int(round(side * self.shape.marker_size / self.shape.board_width))
        for u in self.units:
            board = np.full((side, side), 235, np.uint8)
            marker = cv2.aruco.generateImageMarker(dictionary, u.unit, marker_px)
            o = (side - marker_px) // 2
            board[o:o + marker_px, o:o + marker_px] = np.where(marker > 127, 235, 20)
            out[u.unit] = board
        return out

    # ------------------------------------------------------------- rendering
    def render(self, pose: Pose, conditions: Conditions = Conditions()) -> Rendering:
        cam, sh = self._cam, self.shape
        w, h = cam.width, cam.height
        forward = np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
        right = np.array([math.sin(pose.yaw), -math.cos(pose.yaw)])
        a = (np.arange(w) - cam.cx) / cam.fx
        d = forward[None, :] + a[:, None] * right[None, :]  # (W, 2), forward component 1: t = depth
        c = np.array([pose.x, pose.y])
        sun = np.array([math.cos(conditions.sun_yaw), math.sin(conditions.sun_yaw)])

        image = self._background(pose, a)
        zbuf = np.full((h, w), np.inf)
        owner = np.full((h, w), -1, np.int32)

        # walls: the nearest obstacle edge in each column
        z, edge, s = _ray_segments(c, d, self._walls)
        if len(self._walls):
            e = np.where(np.isfinite(z), edge, 0)
            seg = self._walls[e]
            tangent = seg[:, 1] - seg[:, 0]
            length = np.hypot(*tangent.T)
            normal = np.column_stack([tangent[:, 1], -tangent[:, 0]]) / np.maximum(length, 1e-12)[:, None]
            shade = 0.62 + 0.3 * np.clip(normal @ sun, -1, 1)
            along = s * length
            mask, height = self._span(z, 0.0, self.wall_height, pose.height, zbuf)
            tex = self._wall_tex[(height * 9).astype(int) % 256, (along * 9).astype(int)[None, :] % 256]
            grey = ((150 + 18 * tex) * shade[None, :]).astype(np.float32)
            self._paint(image, zbuf, owner, mask, z, grey, -2, tint=(1.02, 1.0, 0.96))

        for k, unit in enumerate(self.units):
            self._draw_post(image, zbuf, owner, k, unit, c, d, pose, sun)
            self._draw_box(image, zbuf, owner, k, unit, c, d, pose, sun)

        full = self._unoccluded_counts(c, d, pose)
        counts = np.bincount(owner[owner >= 0].ravel() // 2, minlength=len(self.units)) if len(self.units) else []
        small = cv2.resize(image, (self.camera.width, self.camera.height),
                           interpolation=cv2.INTER_AREA)
        out = _finish(small, conditions)
        truth = self._truth(pose, counts, full)
        return Rendering(out, truth)

    def _background(self, pose: Pose, a: np.ndarray) -> np.ndarray:
        """Sky above the horizon, a world-fixed ground texture below it (float32 BGR)."""
        cam = self._cam
        h, w = cam.height, cam.width
        v = np.arange(h, dtype=np.float32)
        image = np.empty((h, w, 3), np.float32)
        sky_t = np.clip((cam.cy - v) / cam.cy, 0, 1)[:, None]
        first = int(math.floor(cam.cy + 0.5)) + 1  # first row below the horizon
        for ch, (base, slope) in enumerate(((235, 25), (225, 20), (215, 25))):
            image[:first, :, ch] = base - slope * sky_t[:first]
        rows = v[first:]
        depth = (pose.height * cam.fy / (rows - cam.cy))[:, None]  # ground distance of each row
        cy, sy = math.cos(pose.yaw), math.sin(pose.yaw)
        a32 = a.astype(np.float32)[None, :]
        ix = ((pose.x + depth * (cy + a32 * sy)) * 4).astype(np.int32) % 256
        iy = ((pose.y + depth * (sy - a32 * cy)) * 4).astype(np.int32) % 256
        tex = self._ground_tex[iy, ix] * (14.0 * np.exp(-depth / 60.0))
        for ch, base in enumerate((118, 128, 138)):
            image[first:, :, ch] = base + tex
        return image

    def _span(self, z: np.ndarray, y0: float, y1: float, cam_h: float, zbuf: np.ndarray):
        """Pixels of a vertical structure from height y0 to y1 at column depths z (of the
        columns `cols`), in front of zbuf[:, cols]: (mask, height) over those columns."""
        cam = self._cam
        with np.errstate(invalid="ignore", over="ignore"):
            height = cam_h - (self._rows - cam.cy) * z[None, :] / cam.fy
            mask = (height >= y0) & (height <= y1) & np.isfinite(z)[None, :] & (z[None, :] < zbuf)
        return mask, np.where(mask, height, 0.0)

    @staticmethod
    def _paint(image, zbuf, owner, mask, z, colour, who: int, tint=None) -> None:
        """Write `colour` where `mask` (views of some columns): (w, 3) per column, or a grey
        (H, w) image times `tint` per channel."""
        zz = np.broadcast_to(z[None, :], mask.shape)
        zbuf[mask] = zz[mask]
        owner[mask] = who
        if tint is not None:
            values = colour[mask]
            for ch in range(3):
                image[..., ch][mask] = values * tint[ch]
            return
        image[mask] = np.broadcast_to(colour[None, :, :], (*mask.shape, 3))[mask]

    def _post_hits(self, unit: UnitLook, c, d):
        r = self.shape.post_radius
        oc = c - np.array([unit.x, unit.y])
        dd = np.einsum("ij,ij->i", d, d)
        b = d @ oc
        disc = b * b - dd * (oc @ oc - r * r)
        with np.errstate(invalid="ignore"):
            t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
        return np.where(t > 0.05, t, np.inf)

    def _draw_post(self, image, zbuf, owner, k, unit, c, d, pose, sun) -> None:
        z = self._post_hits(unit, c, d)
        cols = _finite_columns(z)
        if cols is None:
            return
        z, d = z[cols], d[cols]
        hit = c[None, :] + np.where(np.isfinite(z), z, 0.0)[:, None] * d
        n = (hit - np.array([unit.x, unit.y])) / self.shape.post_radius
        shade = 0.5 + 0.45 * np.clip(n @ sun, 0, 1) + 0.05 * np.clip(-(n * d).sum(1) / np.hypot(*d.T), 0, 1)
        if unit.colour is None:
            base = np.array([128.0, 128.0, 128.0])
        else:
            hsv = np.uint8([[[PAINT_HUE[unit.colour], 215, 230]]])
            base = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(float)
        colour = base[None, :] * shade[:, None]
        mask, _ = self._span(z, 0.0, self.shape.board_bottom, pose.height, zbuf[:, cols])
        self._paint(image[:, cols], zbuf[:, cols], owner[:, cols], mask, z, colour, 2 * k)

    def _draw_box(self, image, zbuf, owner, k, unit, c, d, pose, sun) -> None:
        faces = self._faces[k]
        z, face, s = _ray_segments(c, d, faces, front_only=True)
        cols = _finite_columns(z)
        if cols is None:
            return
        z, face, s = z[cols], face[cols], s[cols]
        sh = self.shape
        mask, height = self._span(z, sh.board_bottom, sh.board_top, pose.height, zbuf[:, cols])
        tex = self._board_textures[unit.unit]
        side = tex.shape[0]
        ty = np.clip(((sh.board_top - height) / sh.board_width * side).astype(int), 0, side - 1)
        tx = np.clip((s * side).astype(int), 0, side - 1)
        grey = tex[ty, tx[None, :]].astype(float)
        f = faces[np.where(np.isfinite(z), face, 0)]
        tangent = f[:, 1] - f[:, 0]
        normal = np.column_stack([tangent[:, 1], -tangent[:, 0]]) / np.hypot(*tangent.T)[:, None]
        shade = 0.7 + 0.3 * np.clip(normal @ sun, -1, 1)
        self._paint(image[:, cols], zbuf[:, cols], owner[:, cols], mask, z, grey * shade[None, :], 2 * k + 1,
                    tint=(1.0, 1.0, 1.0))

    def _unoccluded_counts(self, c, d, pose) -> np.ndarray:
        """Pixels each unit would cover with nothing in front of it."""
        out = np.zeros(len(self.units))
        sh = self.shape
        for k, unit in enumerate(self.units):
            for z, y0, y1 in ((self._post_hits(unit, c, d), 0.0, sh.board_bottom),
                              (_ray_segments(c, d, self._faces[k], front_only=True)[0], sh.board_bottom, sh.board_top)):
                cols = _finite_columns(z)
                if cols is not None:
                    out[k] += self._span(z[cols], y0, y1, pose.height, np.inf)[0].sum()
        return out

    def _truth(self, pose: Pose, counts, full) -> tuple[UnitTruth, ...]:
        if not self.units:
            return ()
        p = np.array([[u.x, u.y] for u in self.units])
        rel = p - np.array([pose.x, pose.y])
        fwd = rel @ np.array([math.cos(pose.yaw), math.sin(pose.yaw)])
        side = rel @ np.array([math.sin(pose.yaw), -math.cos(pose.yaw)])
        bearing = np.degrees(np.arctan2(-side, fwd))
        rng = np.hypot(fwd, side)
        los = visible_pairs(self.world, np.repeat([[pose.x, pose.y]], len(p), axis=0), p)
        half = np.degrees(np.arctan2(self.shape.board_width / math.sqrt(2), np.maximum(rng, 1e-9)))
        in_view = (fwd > 0) & (np.abs(bearing) + half <= self.camera.hfov_deg / 2)
        return tuple(UnitTruth(u.unit, float(bearing[k]), float(rng[k]), bool(los[k]), bool(in_view[k]),
                               float(counts[k] / full[k]) if full[k] > 0 else 0.0)
                     for k, u in enumerate(self.units))


def _finite_columns(z: np.ndarray) -> slice | None:
    """The smallest column range holding every finite depth, or None."""
    idx = np.flatnonzero(np.isfinite(z))
    return slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) else None


def _faces(units: Sequence[UnitLook], shape: UnitShape) -> np.ndarray:
    """(U, 4, 2, 2): each unit's four box faces as segments from the viewer's left to right."""
    half = shape.board_width / 2
    out = np.zeros((len(units), 4, 2, 2))
    for k, u in enumerate(units):
        for j in range(4):
            ang = u.yaw + j * math.pi / 2
            n = np.array([math.cos(ang), math.sin(ang)])
            r = np.array([-n[1], n[0]])  # right of a viewer looking along -n
            centre = np.array([u.x, u.y]) + n * half
            out[k, j] = [centre - r * half, centre + r * half]
    return out


def _ray_segments(c: np.ndarray, d: np.ndarray, segs: np.ndarray, front_only: bool = False):
    """Nearest hit per ray of C + t·d (t > 0) with segments A→B: (t, segment index, position along 0..1).

    `front_only` keeps segments seen from their right side (outward faces of a box whose
    segments run viewer-left to right).
    """
    segs = np.asarray(segs, float).reshape(-1, 2, 2)
    n_rays = len(d)
    if not len(segs):
        return np.full(n_rays, np.inf), np.zeros(n_rays, int), np.zeros(n_rays)
    a, b = segs[:, 0], segs[:, 1]
    e = b - a  # (S, 2)
    ac = a - c  # (S, 2)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ac[None, :, 0] * e[None, :, 1] - ac[None, :, 1] * e[None, :, 0]) / den
        s = (ac[None, :, 0] * d[:, None, 1] - ac[None, :, 1] * d[:, None, 0]) / den
    ok = (t > 0.05) & (s >= 0) & (s <= 1) & (den != 0)
    if front_only:
        ok &= den < 0  # seen from the outside: the ray crosses the face from its outer side
    t = np.where(ok, t, np.inf)
    k = np.argmin(t, axis=1)
    rows = np.arange(n_rays)
    return t[rows, k], k, np.where(np.isfinite(t[rows, k]), s[rows, k], 0.0)


def _finish(image: np.ndarray, cond: Conditions) -> np.ndarray:
    """Light, blur and noise on a float BGR frame; uint8 out."""
    h, w = image.shape[:2]
    rng = np.random.default_rng(cond.seed)
    ramp = np.linspace(1.08, 0.92, w, dtype=np.float32)[None, :, None]  # uneven light across the frame
    img = image * np.float32(cond.gain) * np.asarray(cond.cast, np.float32)[None, None, :] * ramp
    if cond.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), cond.blur_sigma)
    if cond.motion_px > 1:
        img = cv2.filter2D(img, -1, np.full((1, cond.motion_px), 1.0 / cond.motion_px, np.float32))
    img = img + rng.normal(0, cond.noise_sigma, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- scenarios
def random_view(world: World, rng: np.random.Generator, n_units: int = 6, max_range: float = 40.0,
                clearance: float = 0.6) -> tuple[Pose, list[UnitLook]]:
    """A camera pose in free space and `n_units` units around its view direction, most in
    front of it at 2..max_range metres, a few elsewhere; colours from COLOURS, one each."""
    colours = list(COLOURS)
    x0, y0, x1, y1 = world.bounds
    inflated = [ob.buffer(clearance) for ob in world.obstacles]
    free = world.boundary.buffer(-clearance)

    def clear(p) -> bool:
        pt = shapely.Point(p)
        return free.contains(pt) and not any(ob.contains(pt) for ob in inflated)

    while True:
        c = rng.uniform([x0, y0], [x1, y1])
        if clear(c):
            break
    yaw = float(rng.uniform(0, 2 * math.pi))
    units: list[UnitLook] = []
    ids = rng.choice(np.arange(1, 50), size=n_units, replace=False)
    tries = 0
    while len(units) < n_units and tries < 2000:
        tries += 1
        behind = rng.random() < 0.15
        bearing = rng.uniform(-math.pi, math.pi) if behind else rng.uniform(-0.6, 0.6)
        dist = rng.uniform(2.0, max_range)
        p = c + dist * np.array([math.cos(yaw + bearing), math.sin(yaw + bearing)])
        if not clear(p) or any(math.hypot(p[0] - u.x, p[1] - u.y) < 1.5 for u in units):
            continue
        k = len(units)
        units.append(UnitLook(int(ids[k]), float(p[0]), float(p[1]), colours[k % len(colours)] if k < len(colours) else None,
                              float(rng.uniform(0, math.pi / 2))))
    return Pose(float(c[0]), float(c[1]), yaw), units


@dataclass(frozen=True)
class FrameScore:
    """One frame's detections against its truth.

    `relevant` are the units that must be found: in line of sight (no wall between), wholly
    inside the image, within `max_range`, and not mostly hidden behind other units (at least
    half of their pixels show). A detection is true when its unit shows at least one pixel;
    `bearing_errors` (degrees) are those of detections of relevant units.
    """

    relevant: frozenset[int]
    found: frozenset[int]
    true_detections: int
    false_detections: tuple[int, ...]
    bearing_errors: tuple[float, ...]
    range_errors: tuple[float, ...]


def score(detections, rendering: Rendering, max_range: float = 30.0) -> FrameScore:
    """Match `rover.detect.Detection`s to a rendering's ground truth by unit id."""
    truth = {t.unit: t for t in rendering.truth}
    relevant = frozenset(t.unit for t in rendering.truth
                         if t.line_of_sight and t.in_view and t.range_m <= max_range and t.visible_fraction >= 0.5)
    true, false, bearings, ranges = 0, [], [], []
    for d in detections:
        t = truth.get(d.unit)
        if t is None or t.visible_fraction <= 0:
            false.append(d.unit)
            continue
        true += 1
        if d.unit in relevant:
            bearings.append(abs((d.bearing_deg - t.bearing_deg + 180.0) % 360.0 - 180.0))
            if d.range_m is not None:
                ranges.append(abs(d.range_m - t.range_m))
    found = frozenset(d.unit for d in detections) & relevant
    return FrameScore(relevant, found, true, tuple(false), tuple(bearings), tuple(ranges))
