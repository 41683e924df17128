"""Lens distortion: a synthetic street seen through known lenses comes back as the pinhole street.

The distorted frames are made independently of the library: for every pixel of the distorted image,
``cv2.undistortPoints`` (radtan) / ``cv2.fisheye.undistortPoints`` (iterated to 1e-12) gives the ray
it sees, and the pinhole render is sampled where that ray lands (``cv2.remap``). The round trip through
OpenCV's forward model (``projectPoints`` / ``fisheye.distortPoints``) is checked to 1e-6 px first.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from gpa_adapt.data import ImageFileSequence, open_sequence, windows
from gpa_adapt.data.distortion import LensDistortion, parse_distortion
from gpa_adapt.data.undistort import UndistortedSequence, Undistortion, undistort_sequence
from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.synth import render_sequence
from numpy_warp import numpy_inverse_warp, numpy_source_coordinates
from test_data_support import textures, write_folder, write_image, write_video

H, W = 128, 416
BRNO_LIKE = (-0.17245433, 0.11239016, -1.5253720e-4, 3.8487261e-4, -0.020770262)
FISHEYE = (-0.02, 0.01, -0.005, 0.001)
LENSES = {"radtan": (BRNO_LIKE, 1.2), "fisheye": (FISHEYE, 1.35)}
"""model -> (coefficients, focal scale of the distorted camera against the render's K)."""
MARGIN = 4
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)


@pytest.fixture(scope="module")
def street():
    return render_sequence("clear", frames=6, size=(H, W), seed=0).to_numpy()


def distorted_camera(model: str, K_pinhole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    coeffs, scale = LENSES[model]
    K = K_pinhole.copy()
    K[0, 0] *= scale
    K[1, 1] *= scale
    return K, np.array(coeffs)


def distort(street: dict, model: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(K_d, D, images (N, H, W, 3) float32, depth (N, H, W))`` of the street seen through the lens."""
    K_p = street["K"]
    K_d, D = distorted_camera(model, K_p)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    if model == "fisheye":
        rays = cv2.fisheye.undistortPoints(pixels, K_d, D, criteria=_CRITERIA).reshape(-1, 2)
        back = cv2.fisheye.distortPoints(rays[None], K_d, D).reshape(-1, 2)
    else:
        rays = cv2.undistortPoints(pixels, K_d, D, criteria=_CRITERIA).reshape(-1, 2)
        rays3 = np.concatenate([rays, np.ones((len(rays), 1))], 1)
        back = cv2.projectPoints(rays3, np.zeros(3), np.zeros(3), K_d, D)[0].reshape(-1, 2)
    assert np.abs(back - pixels.reshape(-1, 2)).max() < 1e-6  # the rays obey OpenCV's forward model
    source = rays @ K_p[:2, :2].T + K_p[:2, 2]
    map_x = source[:, 0].reshape(H, W).astype(np.float32)
    map_y = source[:, 1].reshape(H, W).astype(np.float32)
    assert map_x.min() > 0 and map_x.max() < W - 1 and map_y.min() > 0 and map_y.max() < H - 1
    images = np.stack([cv2.remap(im, map_x, map_y, cv2.INTER_LINEAR) for im in street["images"]])
    depth = np.stack([cv2.remap(z, map_x, map_y, cv2.INTER_NEAREST) for z in street["depth"]])
    return K_d, D, images, depth


def pinhole_view(
    street: dict, K_new: np.ndarray, hw: tuple[int, int] = (H, W)
) -> tuple[np.ndarray, np.ndarray]:
    """The render resampled to another pinhole camera ``K_new`` of size ``hw``: images, depth."""
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    pixels = np.stack([u, v, np.ones_like(u)], -1) @ (street["K"] @ np.linalg.inv(K_new)).T
    map_x = (pixels[..., 0] / pixels[..., 2]).astype(np.float32)
    map_y = (pixels[..., 1] / pixels[..., 2]).astype(np.float32)
    images = np.stack([cv2.remap(im, map_x, map_y, cv2.INTER_LINEAR) for im in street["images"]])
    depth = np.stack([cv2.remap(z, map_x, map_y, cv2.INTER_NEAREST) for z in street["depth"]])
    return images, depth


def static_warp_error(
    street: dict, images: np.ndarray, depth: np.ndarray, K: np.ndarray, t: int, s: int
) -> float:
    """Mean |I_t - warp(I_s)| with GT depth and poses over covisible pixels away from the border."""
    T = np.linalg.inv(street["poses"][s]) @ street["poses"][t]
    warped, valid = numpy_inverse_warp(images[s], depth[t], K, T)
    u_s, v_s, z_s = numpy_source_coordinates(depth[t], K, T)
    seen = cv2.remap(depth[s], u_s.astype(np.float32), v_s.astype(np.float32), cv2.INTER_NEAREST)
    chosen = valid & (np.abs(seen - z_s) < 0.03 * z_s)
    interior = np.zeros_like(chosen)
    interior[MARGIN:-MARGIN, MARGIN:-MARGIN] = True
    chosen &= interior
    assert chosen.sum() > 0.25 * chosen.size
    return float(np.abs(warped - images[t]).mean(-1)[chosen].mean())


def to_uint8(images: np.ndarray) -> np.ndarray:
    return (images * 255).round().clip(0, 255).astype(np.uint8)


def write_distorted_folder(root: Path, images: np.ndarray, lines: str) -> None:
    for i, image in enumerate(to_uint8(images)):
        write_image(root / f"{i:06d}.png", image)
    (root / "intrinsics.yaml").write_text(lines)


def read_all(seq) -> np.ndarray:
    return np.stack([seq.frame(i).permute(1, 2, 0).numpy() for i in range(len(seq))])


def image_errors(frames: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """Mean and 99th percentile of the per-pixel mean |difference| away from the border."""
    error = np.abs(frames - reference)[:, MARGIN:-MARGIN, MARGIN:-MARGIN].mean(-1)
    return float(error.mean()), float(np.quantile(error, 0.99))


@pytest.mark.parametrize("model", ["radtan", "fisheye"])
def test_undistorted_folder_frames_are_the_pinhole_street(street, model, tmp_path):
    K_d, D, distorted, distorted_depth = distort(street, model)
    K_lines = "".join(f"  - [{', '.join(f'{float(v)!r}' for v in row)}]\n" for row in K_d)
    model_line = "distortion_model: fisheye\n" if model == "fisheye" else ""
    write_distorted_folder(
        tmp_path,
        distorted,
        f"K:\n{K_lines}dist: {[float(v) for v in D]!r}\n{model_line}width: {W}\nheight: {H}\n",
    )
    seq = open_sequence(tmp_path, fps=10)
    assert isinstance(seq, UndistortedSequence) and seq.distortion == LensDistortion(model, tuple(D))
    torch.testing.assert_close(seq.K_distorted.double(), torch.from_numpy(K_d), rtol=1e-6, atol=1e-4)
    K_new = seq.K.double().numpy()
    assert seq.image_size == (H, W) and len(seq) == 6 and seq.files[0].name == "000000.png"
    frames = read_all(seq)
    reference, reference_depth = pinhole_view(street, K_new)
    mean, p99 = image_errors(frames, reference)
    raw_mean, _ = image_errors(distorted, reference)
    # Two bilinear resamplings and 8-bit storage: 0.4 % mean, 3.7 % at the 99th percentile (sharp edges).
    assert mean < 0.007 and p99 < 0.06, (mean, p99)
    assert raw_mean > 6 * mean, (raw_mean, mean)  # the distorted frames themselves are far off
    # GT warp error (GT depth and poses) on the undistorted frames: as low as on the pinhole render
    # (measured within 3 %), while the distorted frames warped as if pinhole are 1.24-1.84x worse.
    ratios = []
    for t, s in ((1, 2), (3, 5), (0, 1)):
        pinhole = static_warp_error(street, street["images"], street["depth"], street["K"], t, s)
        undistorted = static_warp_error(street, frames, reference_depth, K_new, t, s)
        as_if_pinhole = static_warp_error(street, distorted, distorted_depth, K_d, t, s)
        assert undistorted < 1.08 * pinhole, (t, s, undistorted, pinhole)
        ratios.append(as_if_pinhole / undistorted)
    assert min(ratios) > 1.15 and np.mean(ratios) > 1.3, ratios


def test_windows_resize_and_crop_undistorted_frames_with_exact_intrinsics(street, tmp_path):
    K_d, D, distorted, _ = distort(street, "radtan")
    write_distorted_folder(
        tmp_path,
        distorted,
        "".join(
            f"{n}: {float(v)!r}\n" for n, v in zip(("fx", "fy", "cx", "cy"), K_d[[0, 1, 0, 1], [0, 1, 2, 2]])
        )
        + "".join(f"{n}: {float(v)!r}\n" for n, v in zip(("k1", "k2", "p1", "p2", "k3"), D)),
    )
    seq = open_sequence(tmp_path)
    assert seq.distortion.coeffs == tuple(D)
    for resize, mode in (((98, 322), "resize"), ((112, 308), "crop")):
        window = next(iter(windows(seq, window=2, resize=resize, mode=mode)))
        K_window = window["intrinsics"].double().numpy()
        reference, _ = pinhole_view(street, K_window, resize)
        frames = window["images"].permute(0, 2, 3, 1).numpy()
        mean, p99 = image_errors(frames, reference[:2])
        assert mean < 0.008 and p99 < 0.07, (resize, mode, mean, p99)


def test_video_with_fisheye_options_is_undistorted(street, tmp_path):
    K_d, D, distorted, _ = distort(street, "fisheye")
    path = tmp_path / "drive.mp4"
    write_video(path, to_uint8(distorted), fps=10.0)
    K_text = "[" + ",".join("[" + ",".join(repr(float(v)) for v in row) + "]" for row in K_d) + "]"
    seq = open_sequence(f"{path}?K={K_text}&dist={','.join(repr(float(v)) for v in D)}&dist_model=fisheye")
    assert isinstance(seq, UndistortedSequence) and seq.distortion.model == "fisheye"
    assert seq.frame_indices.tolist() == list(range(6))
    frames = read_all(seq)
    reference, _ = pinhole_view(street, seq.K.double().numpy())
    mean, _ = image_errors(frames, reference)
    raw = np.stack([seq.base.frame(i).permute(1, 2, 0).numpy() for i in range(6)])
    raw_mean, _ = image_errors(raw, reference)
    assert mean < 0.02 and raw_mean > 2.5 * mean, (mean, raw_mean)  # mp4v is lossy
    same = open_sequence(path, K=K_d, dist=list(D), dist_model="equidistant")
    torch.testing.assert_close(same.K, seq.K)
    sidecar = {"camera_matrix": {"rows": 3, "cols": 3, "data": K_d.reshape(-1).tolist()}}
    sidecar |= {"distortion_model": "equidistant", "distortion_coefficients": [float(v) for v in D]}
    (tmp_path / "drive.yaml").write_text(yaml.safe_dump(sidecar | {"image_width": W, "image_height": H}))
    from_file = open_sequence(path)
    assert from_file.distortion == seq.distortion and torch.equal(from_file.K, seq.K)
    revived = pickle.loads(pickle.dumps(seq))  # data-loader workers rebuild the maps themselves
    assert revived.undistortion._maps is None and np.array_equal(revived.frame_array(3), seq.frame_array(3))


def test_zero_distortion_is_bit_identical_to_the_pinhole_path(tmp_path):
    write_folder(tmp_path / "plain", count=5)
    write_folder(tmp_path / "zero", count=5)
    with open(tmp_path / "zero" / "intrinsics.yaml", "a") as handle:
        handle.write("dist: [0.0, 0.0, 0.0, 0.0, 0.0]\n")
    plain, zero = open_sequence(tmp_path / "plain"), open_sequence(tmp_path / "zero")
    assert type(zero) is ImageFileSequence and torch.equal(zero.K, plain.K)
    for a, b in zip(windows(plain, window=3, resize=(20, 28)), windows(zero, window=3, resize=(20, 28))):
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["intrinsics"], b["intrinsics"])
    assert open_sequence(tmp_path / "plain", dist=[0, 0, 0, 0], dist_model="fisheye") is not None
    assert type(open_sequence(tmp_path / "plain", dist="0,0,0,0")) is ImageFileSequence
    assert undistort_sequence(plain, None) is plain


@pytest.mark.parametrize(
    ("model", "coeffs", "principal_shift"),
    [
        ("radtan", BRNO_LIKE, (0.0, 0.0)),
        ("radtan", (0.1, 0.02, 0.0, 0.0), (0.0, 0.0)),  # pincushion
        ("radtan", (-0.3, 0.08, 0.001, -0.002, 0.0, 0.1, 0.0, 0.01), (10.0, -6.0)),
        ("fisheye", (0.085, -0.0, -0.002, -0.003), (25.0, 8.0)),  # OpenCV's K leaves a sliver here
    ],
)
def test_every_undistorted_pixel_samples_inside_the_recorded_image(model, coeffs, principal_shift):
    K = np.array(
        [[300.0, 0.0, 203.8 + principal_shift[0]], [0.0, 300.0, 58.6 + principal_shift[1]], [0, 0, 1]]
    )
    undistortion = Undistortion(K, LensDistortion(model, coeffs), (H, W))
    init = cv2.fisheye.initUndistortRectifyMap if model == "fisheye" else cv2.initUndistortRectifyMap
    map_x, map_y = init(K, np.array(coeffs), np.eye(3), undistortion.K, (W, H), cv2.CV_32FC1)
    tol = 1e-3
    assert (
        map_x.min() >= -tol
        and map_x.max() <= W - 1 + tol
        and map_y.min() >= -tol
        and map_y.max() <= H - 1 + tol
    )
    # Independent forward model: output pixel -> ray through K_new -> OpenCV projection = map entry.
    rng = np.random.default_rng(0)
    pixels = np.stack([rng.integers(0, W, 50), rng.integers(0, H, 50)], 1)
    rays = np.concatenate([pixels, np.ones((50, 1))], 1) @ np.linalg.inv(undistortion.K).T
    zero = np.zeros(3)
    if model == "fisheye":
        expected = cv2.fisheye.projectPoints(rays[None], zero, zero, K, np.array(coeffs))[0].reshape(-1, 2)
    else:
        expected = cv2.projectPoints(rays, zero, zero, K, np.array(coeffs))[0].reshape(-1, 2)
    got = np.stack([map_x[pixels[:, 1], pixels[:, 0]], map_y[pixels[:, 1], pixels[:, 0]]], 1)
    np.testing.assert_allclose(got, expected, atol=1e-2)
    # Tight: a slightly wider view (1 % less zoom) would sample outside.
    wider = undistortion.K.copy()
    wider[0, 0] *= 0.99
    wider[1, 1] *= 0.99
    map_x, map_y = init(K, np.array(coeffs), np.eye(3), wider, (W, H), cv2.CV_32FC1)
    assert map_x.min() < 0 or map_x.max() > W - 1 or map_y.min() < 0 or map_y.max() > H - 1
    if model == "fisheye":  # this case needs the correction on top of OpenCV's balance=0 matrix
        assert undistortion.zoom > 1.001


def test_parse_distortion_forms():
    expected = LensDistortion("radtan", (-0.1, 0.02, 0.001, -0.002, 0.003))
    assert parse_distortion([-0.1, 0.02, 0.001, -0.002, 0.003]) == expected
    assert parse_distortion("-0.1, 0.02, 0.001, -0.002, 0.003") == expected
    assert parse_distortion("[-0.1, 0.02, 0.001, -0.002, 0.003]", "plumb_bob") == expected
    assert parse_distortion({"rows": 1, "cols": 5, "data": [-0.1, 0.02, 0.001, -0.002, 0.003]}) == expected
    assert parse_distortion(np.array([[-0.1, 0.02, 0.001, -0.002, 0.003]])) == expected
    assert parse_distortion({"k1": -0.1, "k2": 0.02}) == LensDistortion("radtan", (-0.1, 0.02, 0.0, 0.0))
    assert parse_distortion({"k1": 0.1, "k4": 0.2}, "equidistant") == LensDistortion(
        "fisheye", (0.1, 0, 0, 0.2)
    )
    assert parse_distortion(None) is None and parse_distortion([0, 0, 0, 0], "none") is None
    assert LensDistortion("fisheye", (0.0,) * 4).is_zero


def test_malformed_distortion_in_files_names_the_file_and_key(tmp_path):
    write_folder(tmp_path, count=3)
    base = (tmp_path / "intrinsics.yaml").read_text()
    cases = {
        "dist: [0.1, 0.2, 0.3]\n": r"intrinsics\.yaml key 'dist': a radtan distortion needs 4, 5 or 8 "
        r"coefficients \(k1, k2, p1, p2, k3, k4, k5, k6\), got 3",
        "D: [0.1, .nan, 0.0, 0.0]\n": r"intrinsics\.yaml key 'D': distortion coefficients must be finite",
        "dist: [0.1, 0.0, 0.0, 0.0, 0.0]\ndistortion_model: fisheye\n": r"intrinsics\.yaml key 'dist': a "
        r"fisheye distortion needs 4 coefficients \(k1, k2, k3, k4\), got 5",
        "dist: [0.1, 0.0, 0.0, 0.0]\ndistortion_model: mei\n": r"intrinsics\.yaml key 'dist': unknown "
        r"distortion model 'mei'; expected one of \['fisheye', 'radtan'\]",
        "dist: [0.1, x, 0.0, 0.0]\n": r"intrinsics\.yaml key 'dist': distortion coefficients must be numbers",
        "dist: 0.1\n": r"intrinsics\.yaml key 'dist': expected a list of distortion coefficients",
        "k1: 0.1\np1: 0.01\ndistortion_model: fisheye\n": r"intrinsics\.yaml keys \['k1', 'p1'\]: "
        r"coefficient\(s\) \['p1'\] do not belong to a fisheye distortion",
        "k1: abc\n": r"intrinsics\.yaml keys \['k1'\] key 'k1': expected a number, got 'abc'",
        "dist: [0.1, 0.0, 0.0, 0.0]\nk1: 0.1\n": r"intrinsics\.yaml: distortion given twice \(keys "
        r"\['dist', 'k1'\]\)",
        "distortion_model: fisheye\n": r"intrinsics\.yaml key 'distortion_model': distortion model "
        r"'fisheye' given without coefficients",
        "dist: [0.1, 0.0, 0.0, 0.0]\ndistortion_model: none\n": r"intrinsics\.yaml key 'dist': distortion "
        r"model 'none' but non-zero coefficients",
        "width: 32.5\nheight: 24\n": r"intrinsics\.yaml: keys 'width'/'height' must be whole numbers",
    }
    for extra, message in cases.items():
        (tmp_path / "intrinsics.yaml").write_text(base + extra)
        with pytest.raises(DataError, match=message):
            open_sequence(tmp_path)


def test_malformed_distortion_options_name_the_option(tmp_path):
    write_folder(tmp_path, count=3)
    with pytest.raises(
        ConfigError, match=r"image folder .*: option dist: a radtan distortion needs 4, 5 or 8"
    ):
        open_sequence(tmp_path, dist=[0.1, 0.2])
    with pytest.raises(ConfigError, match=r"option dist: unknown distortion model 'fishy'"):
        open_sequence(tmp_path, dist=[0.1, 0.0, 0.0, 0.0], dist_model="fishy")
    with pytest.raises(ConfigError, match=r"option dist_model='fisheye' needs dist=\[k1, k2, \.\.\.\] too"):
        open_sequence(tmp_path, dist_model="fisheye")
    with pytest.raises(ConfigError, match=r"option dist: distortion coefficients must be finite"):
        open_sequence(tmp_path, dist=[0.1, float("inf"), 0.0, 0.0])
    with pytest.raises(ConfigError, match=r"option dist: expected a list of numbers like \[k1, k2, p1, p2\]"):
        open_sequence(tmp_path, dist="[0.1, 0.2")
    write_video(tmp_path / "v.mp4", textures(3, size=(32, 48)), fps=10)
    with pytest.raises(ConfigError, match=r"video .*v\.mp4: option dist: a fisheye distortion needs 4"):
        open_sequence(tmp_path / "v.mp4", K=[40, 40, 24, 16], dist=[0.1] * 5, dist_model="fisheye")
    with pytest.raises(DataError, match=r"video .*v\.mp4: option K: expected a 3x3 matrix"):
        open_sequence(f"{tmp_path / 'v.mp4'}?K=[[40, 0, 24], [0, 40")


def test_impossible_coefficients_are_refused_naming_the_source():
    with pytest.raises(
        DataError, match=r"calib\.yaml: the radtan coefficients \[-5\.0, 0\.0, 0\.0, 0\.0\] fold the image"
    ):
        Undistortion(
            np.array([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]]),
            LensDistortion("radtan", (-5.0, 0, 0, 0)),
            (24, 32),
            "calib.yaml",
        )
    with pytest.raises(DataError, match=r"LensDistortion: a fisheye distortion needs 4 coefficients"):
        LensDistortion("fisheye", (0.1, 0.2))
