"""Rendered camera streams for simulated rovers: MJPEG over HTTP on 127.0.0.1, one per rover.

A rover daemon with `[sensing] camera = "http://127.0.0.1:PORT/rover/3.mjpg"` opens it with
`cv2.VideoCapture` (FFmpeg) as it would open a network camera; `.../rover/3.mjpg?yaw=90` is
a camera of its rig mounted 90° left of the heading. Each frame is drawn by
`sim.camera.Renderer` from the rover's latest published pose (its state's x, y, yaw plus the
mount's yaw) with the
units where they truly are now (`units_now()`), at `fps` frames a second and `width`×`height`
pixels, and sent as one part of a `multipart/x-mixed-replace` response. Rendering runs in a
worker thread, so the event loop keeps receiving. Per frame: O(pixels + columns·edges).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Sequence

import cv2

from planning.world import World

log = logging.getLogger(__name__)

BOUNDARY = b"sightlinkframe"


class CameraFeeds:
    """One MJPEG stream per rover; see the module docstring."""

    def __init__(self, world: World, records, units_now: Callable[[], dict[int, tuple[float, float]]],
                 width: int = 320, height: int = 240, fps: float = 2.0) -> None:
        from rover.detect import CameraModel

        self.world, self.records, self.units_now = world, records, units_now
        self.camera = CameraModel.default().scaled(width, height)
        self.period = 1.0 / fps
        self.port: int | None = None
        self._ready = asyncio.Event()
        self.frames = 0

    async def serve(self, stop: asyncio.Event) -> None:
        server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        async with server:
            await stop.wait()

    async def urls(self, vehicles: Sequence[int], yaws_deg: Sequence[float] = (0.0,)) -> dict[int, list[str]]:
        """Per vehicle, one stream URL per camera of its rig (mount yaws in degrees)."""
        await self._ready.wait()
        return {v: [f"http://127.0.0.1:{self.port}/rover/{v}.mjpg" + (f"?yaw={y:g}" if y else "") for y in yaws_deg]
                for v in vehicles}

    def write_camera_file(self, path: str) -> str:
        """The intrinsics of the rendered frames, in OpenCV's calibration YAML (for camera_file)."""
        self.camera.to_yaml(path)
        return path

    def _pose(self, vehicle: int, mount_deg: float = 0.0):
        from sim.camera import Pose

        state = next((s for _, s in reversed(self.records.states) if s.vehicle_id == vehicle and s.x is not None),
                     None)
        if state is None:
            return None
        return Pose(float(state.x), float(state.y), math.radians((state.yaw_deg or 0.0) + mount_deg))

    def _frame(self, vehicle: int, mount_deg: float = 0.0) -> bytes | None:
        from sim.camera import Conditions, Renderer, UnitLook

        pose = self._pose(vehicle, mount_deg)
        if pose is None:
            return None
        units = [UnitLook(u, float(x), float(y)) for u, (x, y) in self.units_now().items()]
        rendering = Renderer(self.world, units, self.camera, supersample=1).render(pose, Conditions(noise_sigma=1.5))
        ok, jpeg = cv2.imencode(".jpg", rendering.image, [cv2.IMWRITE_JPEG_QUALITY, 85])
        return jpeg.tobytes() if ok else None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            request = await reader.readuntil(b"\r\n\r\n")
            path, _, query = request.split(b" ", 2)[1].decode("ascii", "replace").partition("?")
            try:
                vehicle = int(path.rsplit("/", 1)[-1].removesuffix(".mjpg"))
                mount = float(query.removeprefix("yaw=")) if query.startswith("yaw=") else 0.0
                if not math.isfinite(mount):
                    raise ValueError(query)
            except ValueError:
                writer.write(b"HTTP/1.0 404 Not Found\r\n\r\n")
                return
            writer.write(b"HTTP/1.0 200 OK\r\nCache-Control: no-cache\r\n"
                         b"Content-Type: multipart/x-mixed-replace; boundary=" + BOUNDARY + b"\r\n\r\n")
            loop = asyncio.get_running_loop()
            while True:
                started = loop.time()
                jpeg = await asyncio.to_thread(self._frame, vehicle, mount)
                if jpeg is not None:
                    writer.write(b"--" + BOUNDARY + b"\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                 + str(len(jpeg)).encode() + b"\r\n\r\n" + jpeg + b"\r\n")
                    await writer.drain()
                    self.frames += 1
                await asyncio.sleep(max(0.0, self.period - (loop.time() - started)))
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, IndexError):
            pass
        except asyncio.CancelledError:
            pass  # the mission is over: this stream ends with it, quietly
        except Exception:  # noqa: BLE001 - a frame that cannot be drawn ends this stream, not the mission
            log.exception("camera stream ended")
        finally:
            with contextlib.suppress(Exception):
                writer.close()
