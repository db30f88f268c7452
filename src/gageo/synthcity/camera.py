"""Cameras of SynthCity and the rotation convention that links them to the CMA-Loc ``relative_*`` angles.

World frame: x east, y north, z up, metres. Image coordinates are continuous, origin at the top-left
corner of the top-left pixel, so pixel (col, row) has its centre at (col + 0.5, row + 0.5).

* Satellite: orthographic nadir, north up, fixed GSD. Its camera frame is x east (image right),
  y south (image down), z down (the viewing direction).
* Query (ground / drone): pinhole, square pixels, principal point at the image centre. The renderer
  uses the OpenCV camera frame (x right, y down, z forward); ``c2w`` is that frame's camera-to-world
  rotation.

Rotation convention (official: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` from degrees, pitch defaulting to 90 deg
for ground and 45 deg for drone queries): ``R`` is the query frame expressed in the satellite camera frame,
``R = R_sat^T R_query``, with the query frame taken as (x image-up, y image-right, z forward), i.e. the
OpenCV frame turned by -90 deg about its optical axis (``R_query = c2w @ Rz(-90)``). Under this choice a
level ground camera has pitch 90, a camera 45 deg below the horizon has pitch 45 (the official defaults),
roll 0, and yaw is the heading in the north-up satellite image measured from image-right (east) towards
image-down (south): the forward direction in satellite pixels is (cos yaw, sin yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Satellite camera-to-world rotation (columns = camera axes in the world): x east, y south, z down.
SAT_C2W = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def relative_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """The official GT rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` from angles in degrees."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def query_c2w_from_angles(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """OpenCV camera-to-world rotation of a query camera whose relative angles are (yaw, pitch, roll)."""
    return SAT_C2W @ relative_rotation(yaw, pitch, roll) @ rot_z(90.0)


def relative_rotation_from_c2w(query_c2w: np.ndarray) -> np.ndarray:
    """``R_sat^T R_query`` in the convention above, from an OpenCV camera-to-world rotation."""
    return SAT_C2W.T @ query_c2w @ rot_z(-90.0)


def geodesic_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    """Angle (degrees) of the rotation r1^T r2."""
    cos = (np.trace(r1.T @ r2) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, float(cos)))))


@dataclass(frozen=True)
class PinholeCamera:
    """A perspective camera: centre (world), OpenCV camera-to-world rotation, square image, field of view."""

    center: np.ndarray      # [3] world position
    c2w: np.ndarray         # [3,3] OpenCV axes (right, down, forward) in world coordinates
    size: int               # square image side in pixels
    fov_deg: float          # horizontal (= vertical) field of view

    @property
    def focal(self) -> float:
        return (self.size / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 (standard name of the intrinsic matrix)
        f, c = self.focal, self.size / 2.0
        return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points [...,3] -> camera coordinates [...,3] (z = depth along the optical axis)."""
        return (np.asarray(points, dtype=np.float64) - self.center) @ self.c2w

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [...,3] -> (pixel xy [...,2] continuous, depth [...]). Depth <= 0 is behind."""
        cam = self.to_camera(points)
        z = cam[..., 2]
        safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
        f, c = self.focal, self.size / 2.0
        uv = np.stack([f * cam[..., 0] / safe + c, f * cam[..., 1] / safe + c], axis=-1)
        return uv, z

    def pixel_rays(self) -> np.ndarray:
        """World-frame ray directions [S,S,3] through the pixel centres, scaled so camera z = 1."""
        f, c, s = self.focal, self.size / 2.0, self.size
        coords = (np.arange(s) + 0.5 - c) / f
        x, y = np.meshgrid(coords, coords)
        cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        return cam @ self.c2w.T

    def to_json(self) -> dict:
        return {
            "model": "pinhole",
            "width": self.size,
            "height": self.size,
            "K": np.round(self.K, 6).tolist(),
            "center_world": np.round(self.center, 6).tolist(),
            "c2w_opencv": np.round(self.c2w, 9).tolist(),
            "fov_deg": self.fov_deg,
        }


@dataclass(frozen=True)
class OrthoSatellite:
    """Orthographic nadir camera, north up. ``origin`` is the world (x, y) of the image's top-left corner."""

    origin: tuple[float, float]   # (x_left, y_top) in world metres
    gsd: float                    # metres per pixel
    size: int                     # square image side in pixels
    height: float = 1000.0        # camera altitude, only for the depth of the z-buffer

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [...,3] -> (pixel xy [...,2] continuous, depth [...] below the camera)."""
        p = np.asarray(points, dtype=np.float64)
        u = (p[..., 0] - self.origin[0]) / self.gsd
        v = (self.origin[1] - p[..., 1]) / self.gsd
        return np.stack([u, v], axis=-1), self.height - p[..., 2]

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.origin[0]) / self.gsd, (self.origin[1] - xy[..., 1]) / self.gsd], -1)

    def pixel_centers_world(self) -> tuple[np.ndarray, np.ndarray]:
        """World x [S] (columns) and y [S] (rows) of the pixel centres."""
        idx = np.arange(self.size) + 0.5
        return self.origin[0] + idx * self.gsd, self.origin[1] - idx * self.gsd

    def sub_window(self, col: int, row: int, size: int) -> OrthoSatellite:
        """The camera of the window whose top-left pixel is (col, row) in this image."""
        return OrthoSatellite((self.origin[0] + col * self.gsd, self.origin[1] - row * self.gsd),
                              self.gsd, size, self.height)

    def to_json(self) -> dict:
        return {"model": "orthographic_nadir_north_up", "width": self.size, "height": self.size,
                "origin_world_top_left": [round(self.origin[0], 6), round(self.origin[1], 6)],
                "gsd_m": self.gsd, "c2w": SAT_C2W.tolist()}
