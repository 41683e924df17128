"""Ground-truth checks of the synthetic driving renderer (gpa_adapt.synth)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from gpa_adapt.data.sequence import FrameSequence
from gpa_adapt.errors import ConfigError
from gpa_adapt.synth import list_presets, read_kitti, render_sequence, write_kitti
from gpa_adapt.synth.presets import resolve_knobs
from gpa_adapt.synth.raycast import camera_rays, intersect_boxes, intersect_boxes_dense
from gpa_adapt.synth.render import build_scene, intrinsics_for
from numpy_warp import numpy_inverse_warp, numpy_source_coordinates

STATIC_RATIO = 0.25


@pytest.fixture(scope="module")
def clear40():
    return render_sequence("clear", frames=40, size=(128, 416), seed=0)


@pytest.fixture(scope="module")
def urban():
    return render_sequence("urban", frames=10, size=(96, 312), seed=2)


def warp_errors(seq, target: int, source: int, region: str) -> tuple[float, float, int]:
    """Mean |I_t - warp(I_s)| and mean |I_t - I_s| over the chosen pixels, and their count.

    ``region="static"``: static pixels whose 3-D point is also visible (not occluded, static) in the
    source. ``region="dynamic"``: dynamic target pixels that project inside the source image.
    """
    data = seq.to_numpy()
    image_t, image_s = data["images"][target], data["images"][source]
    depth_t, depth_s = data["depth"][target], data["depth"][source]
    T_t_to_s = np.linalg.inv(data["poses"][source]) @ data["poses"][target]
    warped, valid = numpy_inverse_warp(image_s, depth_t, data["K"], T_t_to_s)
    u_s, v_s, z_s = numpy_source_coordinates(depth_t, data["K"], T_t_to_s)
    maps = u_s.astype(np.float32), v_s.astype(np.float32)
    seen_depth = cv2.remap(depth_s.astype(np.float32), *maps, cv2.INTER_NEAREST)
    seen_dynamic = cv2.remap(data["dynamic_mask"][source].astype(np.uint8), *maps, cv2.INTER_NEAREST) > 0
    if region == "static":
        covisible = valid & (np.abs(seen_depth - z_s) < 0.03 * z_s)
        chosen = covisible & ~data["dynamic_mask"][target] & ~seen_dynamic
    else:
        chosen = valid & data["dynamic_mask"][target]
    warped_error = np.abs(warped - image_t).mean(-1)[chosen].mean()
    unwarped_error = np.abs(image_s - image_t).mean(-1)[chosen].mean()
    return float(warped_error), float(unwarped_error), int(chosen.sum())


def test_shapes_dtypes_ranges_and_sequence_protocol(clear40):
    seq = clear40
    N, H, W = 40, 128, 416
    assert isinstance(seq, FrameSequence)
    assert len(seq) == N and seq.name == "synth-clear-seed0"
    assert seq.images.shape == (N, 3, H, W) and seq.images.dtype == torch.float32
    assert seq.depth.shape == (N, H, W) and seq.depth.dtype == torch.float32
    assert seq.dynamic_mask.shape == (N, H, W) and seq.dynamic_mask.dtype == torch.bool
    assert seq.poses.shape == (N, 4, 4) and seq.poses.dtype == torch.float64
    assert seq.gt_poses is seq.poses
    assert seq.K.shape == (3, 3) and seq.K.dtype == torch.float32
    assert seq.timestamps.dtype == torch.float64
    torch.testing.assert_close(seq.timestamps, torch.arange(N, dtype=torch.float64) / 10.0)
    assert float(seq.images.min()) >= 0.0 and float(seq.images.max()) <= 1.0
    frame = seq.frame(7)
    assert frame.shape == (3, H, W) and frame.dtype == torch.float32 and torch.equal(frame, seq.images[7])
    with pytest.raises(IndexError):
        seq.frame(N)
    # Sky has depth 0, surfaces positive depth; the clear preset has no dynamic pixels.
    assert (seq.depth >= 0).all() and (seq.depth == 0).any() and (seq.depth > 0).float().mean() > 0.5
    assert not seq.dynamic_mask.any()
    # Principal point off-centre like KITTI's, square-ish pixels.
    K = seq.K
    assert abs(float(K[0, 2]) - (W - 1) / 2) > 2 and abs(float(K[1, 2]) - (H - 1) / 2) > 1
    assert float(K[0, 1]) == 0 and float(K[2, 2]) == 1
    torch.testing.assert_close(seq.poses[0], torch.eye(4, dtype=torch.float64))
    R = seq.poses[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(N, 3, 3))


def test_camera_is_165_m_above_a_flat_road(clear40):
    """Road points seen straight ahead at the image bottom lie on one plane 1.65 m below every camera."""
    seq = clear40
    H, W = seq.size
    K_inv = torch.linalg.inv(seq.K.double())
    cx = round(float(seq.K[0, 2]))
    columns = torch.tensor([cx - W // 8, cx, cx + W // 8])
    pixels = torch.stack([columns.double(), torch.full((3,), H - 1.0), torch.ones(3)], dim=-1)
    depth = seq.depth[:, H - 1, columns].double()  # (N, 3)
    local = depth[..., None] * (pixels @ K_inv.T)[None]
    world = torch.einsum("nij,nkj->nki", seq.poses[:, :3, :3], local) + seq.poses[:, None, :3, 3]
    world = world.reshape(-1, 3)
    centroid = world.mean(0)
    normal = torch.linalg.svd(world - centroid).Vh[-1]
    residual = (world - centroid) @ normal
    assert float(residual.abs().max()) < 1e-3
    heights = ((seq.poses[:, :3, 3] - centroid) @ normal).abs()
    torch.testing.assert_close(heights, torch.full_like(heights, 1.65), atol=2e-3, rtol=0)
    # Camera y (down) axis points (nearly) into the road plane: a forward-looking camera.
    down = seq.poses[:, :3, 1] @ normal
    assert float(down.abs().min()) > 0.99


def test_default_trajectory_drives_turns_and_stops(clear40):
    steps = (clear40.poses[1:, :3, 3] - clear40.poses[:-1, :3, 3]).norm(dim=-1)
    stopped = torch.nonzero(steps == 0)[:, 0]
    assert stopped.numel() >= 3, "expected consecutive frames without motion"
    for i in stopped.tolist():
        assert torch.equal(clear40.poses[i], clear40.poses[i + 1])
    assert (steps > 0.3).sum() >= 10, "expected real driving (> 3 m/s) outside the stop"
    speed = steps * 10.0
    assert float(speed.max()) < 15.0
    # Speed changes smoothly (no teleporting).
    assert float((speed[1:] - speed[:-1]).abs().max()) < 2.5


@pytest.mark.parametrize("offset", [1, 3])
def test_ground_truth_warp_reproduces_static_pixels(clear40, offset):
    steps = (clear40.poses[1:, :3, 3] - clear40.poses[:-1, :3, 3]).norm(dim=-1)
    targets = [t for t in (2, 6, 27, 33) if steps[t : t + offset].sum() > 0.3]
    assert len(targets) >= 3
    for t in targets:
        warped, unwarped, count = warp_errors(clear40, t, t + offset, "static")
        assert count > 0.3 * clear40.depth[t].numel()
        assert warped <= STATIC_RATIO * unwarped, (t, offset, warped, unwarped)


def test_dynamic_mask_marks_exactly_the_pixels_that_break_the_static_warp(urban):
    ratios = {"static": [], "dynamic": []}
    for t, s in ((1, 2), (2, 5), (6, 7)):
        for region in ratios:
            warped, unwarped, count = warp_errors(urban, t, s, region)
            assert count > 50, (region, t, s)
            ratios[region].append(warped / unwarped)
    assert max(ratios["static"]) <= STATIC_RATIO, ratios
    assert min(ratios["dynamic"]) >= 1.5 * STATIC_RATIO, ratios
    assert np.mean(ratios["dynamic"]) >= 2 * STATIC_RATIO, ratios


def test_dynamic_mask_equals_the_pixels_that_agents_change(urban):
    """Removing the agents changes the image (and depth) exactly on the dynamic mask."""
    still = render_sequence("urban", frames=10, size=(96, 312), seed=2, vehicles=0, pedestrians=0)
    assert not still.dynamic_mask.any()
    # Tolerances absorb last-bit float differences (vectorised vs scalar code paths for other batch sizes).
    changed = ((urban.images - still.images).abs() > 1e-5).any(dim=1) | (
        (urban.depth - still.depth).abs() > 1e-4
    )
    assert urban.dynamic_mask.float().mean() > 0.01
    assert torch.equal(changed, urban.dynamic_mask)
    torch.testing.assert_close(urban.poses, still.poses, rtol=0, atol=0)


def test_kitti_layout_round_trip(tmp_path):
    seq = render_sequence("clear", frames=6, size=(48, 156), seed=4)
    folder = write_kitti(seq, tmp_path, name="07")
    assert folder == tmp_path / "sequences" / "07"
    assert sorted(p.name for p in (folder / "image_2").iterdir())[:2] == ["000000.png", "000001.png"]
    calib_lines = (folder / "calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in calib_lines] == ["P0", "P1", "P2", "P3", "Tr"]
    assert all(len(line.split(":")[1].split()) == 12 for line in calib_lines)
    pose_rows = (tmp_path / "poses" / "07.txt").read_text().splitlines()
    assert len(pose_rows) == 6 and all(len(row.split()) == 12 for row in pose_rows)
    depth_png = cv2.imread(str(folder / "proj_depth/groundtruth/image_2/000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth_png.dtype == np.uint16 and depth_png.shape == (48, 156)

    back = read_kitti(tmp_path, name="07")
    torch.testing.assert_close(back["poses"], seq.poses, atol=1e-6, rtol=0)
    torch.testing.assert_close(back["K"], seq.K.double(), atol=1e-6, rtol=0)
    torch.testing.assert_close(back["calib"]["P0"], back["calib"]["P2"])
    torch.testing.assert_close(back["timestamps"], seq.timestamps, atol=1e-9, rtol=0)
    assert float((back["images"] - seq.images).abs().max()) <= 0.5 / 255 + 1e-6
    representable = seq.depth < 255.99  # KITTI annotated depth: metres x 256 in 16 bits
    error = (back["depth"] - seq.depth).abs()
    assert float(error[representable].max()) <= 0.5 / 256 + 1e-5
    assert (back["depth"][seq.depth > 256.0] == 0).all() and (back["depth"][seq.depth == 0] == 0).all()


def test_same_seed_same_output_different_seed_different_world():
    a = render_sequence("urban", frames=3, size=(32, 104), seed=5)
    b = render_sequence("urban", frames=3, size=(32, 104), seed=5)
    c = render_sequence("urban", frames=3, size=(32, 104), seed=6)
    for name in ("images", "depth", "dynamic_mask", "poses", "K", "timestamps"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert (a.depth - c.depth).abs().mean() > 0.5
    assert (a.images - c.images).abs().mean() > 0.02


@pytest.mark.parametrize("preset", list_presets())
def test_every_preset_renders(preset):
    seq = render_sequence(preset, frames=5, size=(32, 104), seed=1)
    assert seq.images.shape == (5, 3, 32, 104) and torch.isfinite(seq.images).all()
    assert float(seq.images.min()) >= 0 and float(seq.images.max()) <= 1
    assert (seq.depth > 0).float().mean() > 0.4
    assert seq.name == f"synth-{preset}-seed1"


def test_presets_differ_the_way_they_should():
    size = (48, 156)
    clear = render_sequence("clear", frames=8, size=size, seed=3)
    snow = render_sequence("snow", frames=8, size=size, seed=3)
    dusk = render_sequence("dusk", frames=8, size=size, seed=3)
    road = (clear.depth > 0) & (torch.arange(size[0])[None, :, None] > 0.75 * size[0])
    # Snow: bright ground with less texture, flakes flagged as dynamic, lower contrast overall.
    assert snow.images.mean(1)[road].mean() > clear.images.mean(1)[road].mean() + 0.2
    assert snow.dynamic_mask.any()

    def ground_texture(seq):
        grey = seq.images.mean(1)
        gradient = (grey[:, :, 1:] - grey[:, :, :-1]).abs()
        chosen = (road & ~seq.dynamic_mask)[:, :, 1:] & ~seq.dynamic_mask[:, :, :-1]
        return gradient[chosen].median()

    assert ground_texture(snow) < 0.5 * ground_texture(clear)
    assert snow.images.std() < clear.images.std() + 0.05
    # Dusk: the same street (same seed) darkening over the sequence, while clear stays the same.
    assert torch.equal(dusk.depth, clear.depth)
    assert dusk.images[-1].mean() < 0.5 * dusk.images[0].mean()
    assert abs(float(clear.images[-1].mean() - clear.images[0].mean())) < 0.1


def test_textures_have_gradients_at_quarter_kitti_resolution():
    seq = render_sequence("clear", frames=1, size=(94, 310), seed=0)
    grey = seq.images[0].mean(0)
    gradient = (grey[:, 1:] - grey[:, :-1]).abs()[:-1] + (grey[1:] - grey[:-1]).abs()[:, :-1]
    surface = (seq.depth[0] > 0)[:-1, :-1]
    # Most surface pixels see texture, not flat colour.
    assert (gradient[surface] > 0.004).float().mean() > 0.5


def test_binned_box_intersection_matches_all_pairs():
    knobs = resolve_knobs("urban", {})
    world, poses = build_scene(12, 0, knobs)
    size = (40, 130)
    K = intrinsics_for(size).float()
    rays = camera_rays(K, *size)
    for i in (0, 11):
        rotation = torch.as_tensor(poses[i][:3, :3], dtype=torch.float32)
        origin = torch.as_tensor(poses[i][:3, 3], dtype=torch.float32)
        boxes = world.boxes_at(float(world.drive.times[i]))
        fast = intersect_boxes(origin, rays @ rotation.T, boxes, rotation, K, size)
        slow = intersect_boxes_dense(origin, rays @ rotation.T, boxes)
        assert torch.equal(fast.t, slow.t)
        hit = torch.isfinite(fast.t)
        assert hit.float().mean() > 0.2 and torch.equal(fast.index[hit], slow.index[hit])


def test_bad_arguments_raise_config_errors():
    with pytest.raises(ConfigError, match="unknown synth preset 'fog'"):
        render_sequence("fog", frames=2)
    with pytest.raises(ConfigError, match="unknown synth knob"):
        render_sequence("clear", frames=2, size=(16, 32), sped=3.0)
    with pytest.raises(ConfigError, match="vehicles"):
        render_sequence("clear", frames=2, size=(16, 32), vehicles=-1)
    with pytest.raises(ConfigError, match="frames"):
        render_sequence("clear", frames=0)
    with pytest.raises(ConfigError, match="size"):
        render_sequence("clear", frames=2, size=(128,))
