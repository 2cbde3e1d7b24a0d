"""KITTI velodyne scans to sparse ground-truth depth maps (Monodepth2's ``export_gt_depth`` math).

A scan point X (homogeneous, velodyne frame) lands at ``P_rect_0c @ R_rect_00 @ T_velo_to_cam @ X``
in camera c's rectified image. Points behind the sensor (velodyne x < 0) and outside the image are
dropped; pixel coordinates are rounded and shifted by one (as in the KITTI devkit and Monodepth2);
where several points hit one pixel the nearest wins. The depth stored is the velodyne x coordinate
(Monodepth2's ``vel_depth=True``, used for its Eigen benchmark) or the camera z with ``vel_depth``
False.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lsp.data.kitti_object import read_calib_entries


def velo_to_cam_matrix(calib_velo_to_cam: dict[str, np.ndarray]) -> np.ndarray:
    """4x4 rigid transform velodyne -> reference camera from ``R`` (9 values) and ``T`` (3)."""
    T = np.eye(4)
    T[:3, :3] = calib_velo_to_cam["R"].reshape(3, 3)
    T[:3, 3] = calib_velo_to_cam["T"].reshape(3)
    return T


def velo_to_image_matrix(
    cam_to_cam: dict[str, np.ndarray], velo_to_cam: np.ndarray, camera: int = 2
) -> np.ndarray:
    """3x4 projection of homogeneous velodyne points into camera ``camera``'s rectified image."""
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam_to_cam["R_rect_00"].reshape(3, 3)
    P_rect = cam_to_cam[f"P_rect_0{camera}"].reshape(3, 4)
    return P_rect @ R_rect @ velo_to_cam


def project_velodyne(
    points_velo: np.ndarray, P_velo_to_image: np.ndarray, image_size: tuple[int, int], vel_depth: bool = True
) -> np.ndarray:
    """Sparse depth map float32 (H, W) metres (0 = no point) from velodyne points (N, 3 or 4).

    Args:
        points_velo: scan points in the velodyne frame (reflectance column ignored).
        P_velo_to_image: 3x4 projection from :func:`velo_to_image_matrix`.
        image_size: (W, H) of the rectified image.
        vel_depth: store the velodyne x (forward) coordinate instead of the camera z.
    """
    width, height = image_size
    pts = np.asarray(points_velo, np.float64)[:, :3]
    pts = pts[pts[:, 0] >= 0]
    hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    proj = hom @ P_velo_to_image.T
    z = proj[:, 2]
    front = z > 0
    proj, pts, z = proj[front], pts[front], z[front]
    u = np.round(proj[:, 0] / z) - 1
    v = np.round(proj[:, 1] / z) - 1
    depth_values = pts[:, 0] if vel_depth else z
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, depth_values = u[inside].astype(np.int64), v[inside].astype(np.int64), depth_values[inside]
    depth = np.zeros((height, width), np.float32)
    # Nearest point wins: write far to near, so later (nearer) writes overwrite.
    order = np.argsort(-depth_values)
    depth[v[order], u[order]] = depth_values[order]
    depth[depth < 0] = 0
    return depth


def kitti_gt_depth(data_path: Path, folder: str, frame_index: int, camera: int = 2, vel_depth: bool = True):
    """Ground-truth depth (H, W) of one KITTI raw frame from its velodyne scan and the date's calib."""
    date = folder.split("/", 1)[0]
    cam_to_cam = read_calib_entries(Path(data_path) / date / "calib_cam_to_cam.txt")
    velo_calib = read_calib_entries(Path(data_path) / date / "calib_velo_to_cam.txt")
    P = velo_to_image_matrix(cam_to_cam, velo_to_cam_matrix(velo_calib), camera)
    size_key = f"S_rect_0{camera}"
    size = (int(cam_to_cam[size_key][0]), int(cam_to_cam[size_key][1]))
    scan_path = Path(data_path) / folder / "velodyne_points" / "data" / f"{frame_index:010d}.bin"
    if not scan_path.is_file():
        raise FileNotFoundError(f"velodyne scan missing: {scan_path}")
    scan = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)
    return project_velodyne(scan, P, size, vel_depth)
