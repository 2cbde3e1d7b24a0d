"""Pinhole cameras and rigid poses for the synthetic world.

Conventions (the KITTI/Monodepth2 camera convention everywhere):
- camera frame: x right, y down, z forward; pixel (u, v) = (column, row), integer pixel
  coordinates are pixel centres, so a pixel's ray is K^-1 [u, v, 1] and its z-depth D gives the
  camera-frame point P = D * K^-1 [u, v, 1];
- world frame: x right, y down, z forward at the start, road plane y = 0 (height above the road
  is -y); a camera at height h sits at y = -h;
- poses are world-from-frame rotations R (3, 3) and positions t (3,): p_world = R p_frame + t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# KITTI's rectified colour camera P_rect_02 (2011_09_26) at 1242 x 375.
KITTI_SIZE_WH: tuple[int, int] = (1242, 375)
KITTI_FX_PX, KITTI_FY_PX = 721.5377, 721.5377
KITTI_CX_PX, KITTI_CY_PX = 609.5593, 172.854


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about the y (down) axis: turns +z (forward) toward +x (right) for positive angles."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation about the x (right) axis: turns +z (forward) toward +y (down) for positive angles."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def kitti_intrinsics(width_px: int, height_px: int) -> np.ndarray:
    """KITTI's P_rect_02 intrinsics scaled to an image of ``width_px`` x ``height_px`` (3, 3)."""
    sx = width_px / KITTI_SIZE_WH[0]
    sy = height_px / KITTI_SIZE_WH[1]
    return np.array(
        [
            [KITTI_FX_PX * sx, 0.0, KITTI_CX_PX * sx],
            [0.0, KITTI_FY_PX * sy, KITTI_CY_PX * sy],
            [0.0, 0.0, 1.0],
        ]
    )


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics ``K`` (3, 3) in pixels, image size, world-from-camera pose."""

    K: np.ndarray
    width_px: int
    height_px: int
    R_world_cam: np.ndarray
    t_world_cam: np.ndarray

    @staticmethod
    def on_road(
        K: np.ndarray,
        width_px: int,
        height_px: int,
        x_m: float,
        z_m: float,
        height_m: float,
        heading_rad: float,
        pitch_rad: float = 0.0,
    ) -> Camera:
        """A camera ``height_m`` above the road at (x, z), heading ``heading_rad`` (0 = +z, >0 = right),
        pitched ``pitch_rad`` (>0 = looking down)."""
        R = rot_y(heading_rad) @ rot_x(pitch_rad)
        return Camera(np.asarray(K, np.float64), width_px, height_px, R, np.array([x_m, -height_m, z_m]))

    def pixel_rays(
        self, u0: int = 0, v0: int = 0, u1: int | None = None, v1: int | None = None
    ) -> np.ndarray:
        """Camera-frame rays K^-1 [u, v, 1] (z component 1) for the pixel window [v0:v1, u0:u1].

        Returns float64 (rows, cols, 3); the ray parameter t along it equals the z-depth in metres.
        """
        u1 = self.width_px if u1 is None else u1
        v1 = self.height_px if v1 is None else v1
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        skew = self.K[0, 1]
        v, u = np.mgrid[v0:v1, u0:u1].astype(np.float64)
        y = (v - cy) / fy
        x = (u - cx - skew * y) / fx
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) to pixels (N, 2) and camera z-depths (N,) in metres."""
        p_cam = (np.asarray(points_world, np.float64) - self.t_world_cam) @ self.R_world_cam
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p_cam @ self.K.T)[:, :2] / z[:, None]
        return uv, z

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) in the camera frame (N, 3)."""
        return (np.asarray(points_world, np.float64) - self.t_world_cam) @ self.R_world_cam
