"""Builders for the data tests: tiny textured frames, known poses and files in each layout.

No tests live here; the test modules import these helpers.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

SIZE = (24, 32)
"""(H, W) of the generated frames."""

K_NATIVE = np.array([[30.0, 0.0, 15.3], [0.0, 28.0, 11.6], [0.0, 0.0, 1.0]])


def textures(count: int, size: tuple[int, int] = SIZE, seed: int = 0) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 RGB smooth random textures (low-frequency noise, video-codec friendly)."""
    rng = np.random.default_rng(seed)
    height, width = size
    coarse = rng.random((count, max(2, height // 6), max(2, width // 6), 3)).astype(np.float32)
    frames = [cv2.resize(c, (width, height), interpolation=cv2.INTER_CUBIC) for c in coarse]
    return (np.clip(np.stack(frames), 0, 1) * 255).round().astype(np.uint8)


def write_image(path: Path, rgb: np.ndarray) -> None:
    """Write ``(H, W, 3)`` RGB (or ``(H, W)`` grey) with OpenCV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    assert cv2.imwrite(str(path), image)


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def known_poses(count: int, seed: int = 0) -> np.ndarray:
    """``(N, 4, 4)`` camera-to-world poses: forward drive with yaw/pitch wobble, ``poses[0] = I``."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    for i in range(1, count):
        yaw, pitch = 0.02 * i + 0.01 * rng.standard_normal(), 0.005 * rng.standard_normal()
        poses[i, :3, :3] = rotation_y(yaw) @ rotation_x(pitch)
        poses[i, :3, 3] = [0.1 * np.sin(i), 0.02 * rng.standard_normal(), 0.8 * i]
    return poses


def kitti_rows(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in p[:3].reshape(-1)) + "\n" for p in poses)


def write_folder(root: Path, count: int = 12, names: str = "frame{}.png", seed: int = 0) -> np.ndarray:
    """A generic folder with intrinsics.yaml, times.txt and KITTI poses.txt; returns the frames."""
    frames = textures(count, seed=seed)
    for i, frame in enumerate(frames):
        write_image(root / names.format(i), frame)
    fx, fy, cx, cy = K_NATIVE[0, 0], K_NATIVE[1, 1], K_NATIVE[0, 2], K_NATIVE[1, 2]
    (root / "intrinsics.yaml").write_text(f"fx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}\n")
    (root / "times.txt").write_text("".join(f"{100.0 + 0.05 * i:.6f}\n" for i in range(count)))
    (root / "poses.txt").write_text(kitti_rows(known_poses(count, seed)))
    return frames


def kitti_projections() -> dict[str, np.ndarray]:
    base = np.concatenate([K_NATIVE, np.zeros((3, 1))], 1)
    p2 = base.copy()
    p2[0, 3] = 0.06 * K_NATIVE[0, 0]
    p1 = base.copy()
    p1[0, 3] = -0.54 * K_NATIVE[0, 0]
    p0 = base.copy()
    p0[:, :3] = [[31.0, 0.0, 16.0], [0.0, 31.0, 12.0], [0.0, 0.0, 1.0]]
    return {"P0": p0, "P1": p1, "P2": p2, "P3": p1}


def write_kitti_dataset(root: Path, count: int = 12, sequence: str = "04") -> np.ndarray:
    """``root/sequences/<seq>/{image_0, image_2, calib.txt, times.txt}`` and ``root/poses/<seq>.txt``."""
    seq_dir = root / "sequences" / sequence
    frames = textures(count, seed=3)
    grey = cv2.cvtColor(frames.reshape(-1, SIZE[1], 3), cv2.COLOR_RGB2GRAY).reshape(count, *SIZE)
    for i in range(count):
        write_image(seq_dir / "image_2" / f"{i:06d}.png", frames[i])
        write_image(seq_dir / "image_0" / f"{i:06d}.png", grey[i])
    lines = [
        f"{name}: " + " ".join(f"{v:.12e}" for v in p.reshape(-1)) for name, p in kitti_projections().items()
    ]
    lines.append("Tr: " + " ".join(f"{v:.6e}" for v in np.eye(4)[:3].reshape(-1)))
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n")
    (seq_dir / "times.txt").write_text("".join(f"{0.103 * i:.6e}\n" for i in range(count)))
    (root / "poses").mkdir(parents=True, exist_ok=True)
    (root / "poses" / f"{sequence}.txt").write_text(kitti_rows(known_poses(count, seed=4)))
    return frames


def write_video(path: Path, frames: np.ndarray, fps: float = 10.0) -> None:
    """Write RGB frames with the mp4v (``.mp4``) or MJPG (``.avi``) codec."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fourcc = "MJPG" if path.suffix == ".avi" else "mp4v"
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (frames.shape[2], frames.shape[1])
    )
    assert writer.isOpened(), f"this OpenCV build cannot write {fourcc}"
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


def to_float(frames: np.ndarray) -> torch.Tensor:
    """``(N, H, W, 3)`` uint8 -> ``(N, 3, H, W)`` float in [0, 1]."""
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


class BlobSequence:
    """An in-memory sequence whose frames show one Gaussian blob at the projection of a 3D point.

    Used to check intrinsics and poses after resize/crop/pad/flip by locating the blob.
    """

    def __init__(self, count: int = 10, size: tuple[int, int] = (60, 80), point=(0.6, -0.3, 6.0)) -> None:
        self.name = "blobs"
        self.size = size
        self.K = torch.tensor([[70.0, 0.0, 41.3], [0.0, 66.0, 27.8], [0.0, 0.0, 1.0]])
        poses = np.tile(np.eye(4), (count, 1, 1))
        for i in range(count):
            poses[i, :3, :3] = rotation_y(0.03 * i) @ rotation_x(-0.01 * i)
            poses[i, :3, 3] = [0.05 * i, 0.01 * i, 0.25 * i]
        self.gt_poses = torch.from_numpy(poses)
        self.timestamps = torch.arange(count, dtype=torch.float64) * 0.1
        self.point = np.array([*point, 1.0])

    def __len__(self) -> int:
        return self.gt_poses.shape[0]

    def pixel(self, index: int) -> np.ndarray:
        cam = np.linalg.inv(self.gt_poses[index].numpy()) @ self.point
        uvw = self.K.double().numpy() @ cam[:3]
        return uvw[:2] / uvw[2]

    def frame_array(self, index: int) -> np.ndarray:
        height, width = self.size
        u, v = self.pixel(index)
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 3.0**2))
        grey = (blob * 250).round().astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)

    def frame(self, index: int) -> torch.Tensor:
        return torch.from_numpy(self.frame_array(index)).permute(2, 0, 1).float() / 255.0


class TensorOnly:
    """Wraps a sequence and hides ``frame_array`` (exercises the float-tensor resize path)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name, self.K, self.timestamps, self.gt_poses = (
            inner.name,
            inner.K,
            inner.timestamps,
            inner.gt_poses,
        )

    def __len__(self) -> int:
        return len(self.inner)

    def frame(self, index: int) -> torch.Tensor:
        return self.inner.frame(index)


def blob_centre(image: torch.Tensor) -> np.ndarray:
    """Intensity-weighted centroid ``(u, v)`` of a ``(3, H, W)`` image (background removed)."""
    grey = image.mean(0).double().numpy()
    weights = np.clip(grey - 0.02, 0, None)
    ys, xs = np.mgrid[0 : grey.shape[0], 0 : grey.shape[1]]
    return np.array([(weights * xs).sum(), (weights * ys).sum()]) / weights.sum()


def project(K: torch.Tensor, pose_c2w: torch.Tensor, point_world: np.ndarray) -> np.ndarray:
    cam = np.linalg.inv(pose_c2w.double().numpy()) @ point_world
    uvw = K.double().numpy() @ cam[:3]
    return uvw[:2] / uvw[2]
