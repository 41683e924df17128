"""Plain numpy/OpenCV inverse warping, independent of gpa-adapt's own geometry code.

Used to check the synthetic renderer's ground truth (and, later, the library's warp against it).
Conventions: pixel (u, v) has its centre at integer coordinates; ``T_t_to_s`` maps points from the
target camera into the source camera (``inv(P_s) @ P_t`` for camera-to-world poses).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["numpy_inverse_warp", "numpy_source_coordinates"]


def numpy_source_coordinates(
    depth_t: np.ndarray, K: np.ndarray, T_t_to_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source pixel coordinates ``(u_s, v_s)`` (H, W) and source z-depth (H, W) of every target pixel."""
    H, W = depth_t.shape
    K = np.asarray(K, dtype=np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    points = (pixels @ np.linalg.inv(K).T) * depth_t.reshape(-1, 1).astype(np.float64)
    T = np.asarray(T_t_to_s, dtype=np.float64)
    source = points @ T[:3, :3].T + T[:3, 3]
    z = source[:, 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    projected = source @ K.T
    u_s = (projected[:, 0] / safe).reshape(H, W)
    v_s = (projected[:, 1] / safe).reshape(H, W)
    return u_s, v_s, z.reshape(H, W)


def numpy_inverse_warp(
    src_img: np.ndarray, depth_t: np.ndarray, K: np.ndarray, T_t_to_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``src_img`` (H, W, C) or (H, W) into the target view using the target's depth (H, W).

    Returns the warped image (bilinear ``cv2.remap``, zeros outside) and a validity mask (H, W) bool:
    positive target depth, the point in front of the source camera and inside the source image.
    """
    H, W = depth_t.shape
    u_s, v_s, z_s = numpy_source_coordinates(depth_t, K, T_t_to_s)
    valid = (depth_t > 0) & (z_s > 1e-3) & (u_s >= 0) & (u_s <= W - 1) & (v_s >= 0) & (v_s <= H - 1)
    map_x = np.where(valid, u_s, -10.0).astype(np.float32)
    map_y = np.where(valid, v_s, -10.0).astype(np.float32)
    warped = cv2.remap(
        np.ascontiguousarray(src_img, dtype=np.float32),
        map_x,
        map_y,
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return warped, valid
