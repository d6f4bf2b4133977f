"""Loaders for the real datasets' layouts, read back from tiny fixtures, and their errors."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from PIL import Image

from jpanocal.data import io
from jpanocal.data.folder import FolderDataset
from jpanocal.data.omniscenes import (
    OmniScenesDataset,
    depth_from_pointcloud,
    out_of_room,
    read_pointcloud,
    read_pose,
)
from jpanocal.data.stanford import StanfordDataset, file_stem, parse_name
from oracles import box_depth, rays, zbuffer_depth

H, W = 8, 16
RNG = np.random.default_rng(0)


def _rgb8(h=H, w=W):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _depth16(h=H, w=W):
    raw = RNG.integers(200, 3000, (h, w)).astype(np.uint16)
    raw[0, :3] = 65535  # missing
    raw[1, 0] = 0
    return raw


def _write_stanford(root, area, room_type, k, uuid, h=H, w=W, pose=True):
    stem = file_stem(uuid, room_type, k)
    pano = root / area / "pano"
    (pano / "rgb").mkdir(parents=True, exist_ok=True)
    (pano / "depth").mkdir(parents=True, exist_ok=True)
    rgb, raw = _rgb8(h, w), _depth16(h, w)
    Image.fromarray(rgb).save(pano / "rgb" / f"{stem}_rgb.png")
    Image.fromarray(raw).save(pano / "depth" / f"{stem}_depth.png")
    if pose:
        (pano / "pose").mkdir(exist_ok=True)
        loc = [1.0, 2.0, 1.5]
        (pano / "pose" / f"{stem}_pose.json").write_text(json.dumps({"camera_location": loc}))
    return stem, rgb, raw


@pytest.fixture
def stanford(tmp_path):
    files = {}
    for area, rt, k, uuid in [
        ("area_1", "office", 3, "a" * 32),
        ("area_1", "hallway", 1, "b" * 32),
        ("area_5a", "WC", 2, "c" * 32),
        ("area_5b", "office", 3, "d" * 32),
        ("area_5b", "auditorium", 1, "e" * 32),
    ]:
        stem, rgb, raw = _write_stanford(tmp_path, area, rt, k, uuid)
        files[f"{area}/{stem}"] = (rgb, raw)
    return tmp_path, files


def test_stanford_reads_back_exactly(stanford):
    root, files = stanford
    ds = StanfordDataset(root, H, W)
    assert len(ds) == 5
    for pano in ds:
        rgb, raw = files[pano.camera_id]
        np.testing.assert_array_equal(pano.image, rgb.astype(np.float32) / 255)
        want = np.where(raw == 65535, 0, raw.astype(np.float64) / 512).astype(np.float32)
        np.testing.assert_array_equal(pano.depth, want)
        assert pano.depth[0, 0] == 0 and pano.depth[1, 0] == 0
        assert pano.image.dtype == np.float32 and pano.depth.dtype == np.float32
        np.testing.assert_array_equal(pano.meta["camera_location"], [1.0, 2.0, 1.5])


def test_stanford_parses_rooms_and_handles_area_5a_5b(stanford):
    root, _ = stanford
    ds = StanfordDataset(root, H, W, areas=["area_5a", "area_5b"])
    got = sorted((p.meta["area"], p.room, p.meta["room_type"]) for p in ds)
    assert got == [
        ("area_5a", "WC_2", "WC"),
        ("area_5b", "auditorium_1", "auditorium"),
        ("area_5b", "office_3", "office"),
    ]
    f = parse_name("camera_0a1b_conferenceRoom_12_frame_equirectangular_domain_rgb.png")
    assert (f["room_type"], f["room_no"], f["room"], f["modality"]) == (
        "conferenceRoom",
        "12",
        "conferenceRoom_12",
        "rgb",
    )


def test_stanford_scene_selection(stanford):
    root, _ = stanford
    assert sorted(
        e.meta["room_type"] for e in StanfordDataset(root, H, W, scene="large").entries
    ) == [
        "auditorium",
        "hallway",
    ]
    assert [e.meta["room_type"] for e in StanfordDataset(root, H, W, scene="small").entries] == [
        "WC"
    ]


def test_stanford_resizes_rgb_by_area_and_depth_by_nearest(stanford):
    from skimage.transform import resize

    root, files = stanford
    ds = StanfordDataset(root, 4, 8, areas=["area_1"])
    pano = ds.load(0)
    rgb, raw = files[pano.camera_id]
    ref = resize(rgb.astype(np.float64) / 255, (4, 8, 3), order=1, anti_aliasing=True)
    # The loader runs the same skimage resize and returns float32: rounding of values in
    # [0, 1] (≤ 6e-8), plus its /255 scaling if done in float32
    np.testing.assert_allclose(pano.image, ref, atol=1e-6)
    full = np.where(raw == 65535, 0, raw / 512)
    np.testing.assert_allclose(pano.depth, full[1::2, 1::2], rtol=1e-7)  # pixel-centre nearest


def test_streaming_and_batching(stanford):
    root, _ = stanford
    ds = StanfordDataset(root, H, W)
    it = iter(ds)
    first = next(it)
    assert isinstance(first, io.Panorama)
    sizes = [len(b) for b in ds.batches(2)]
    assert sizes == [2, 2, 1]
    assert [len(b) for b in io.batched(range(7), 3)] == [3, 3, 1]
    with pytest.raises(ValueError, match="positive int"):
        list(io.batched(range(3), 0))


def test_split_cameras_is_per_room_and_deterministic():
    entries = [io.Entry(f"cam{i:02d}", f"room{i % 3}", {}, {"area": "area_1"}) for i in range(30)]
    train, test = io.split_cameras(entries, 0.1, seed=1)
    assert len(train) == 3 and len(test) == 27  # one camera per room (10 % of 10)
    assert sorted(e.room for e in train) == ["room0", "room1", "room2"]
    again, _ = io.split_cameras(list(reversed(entries)), 0.1, seed=1)
    assert {e.camera_id for e in again} == {e.camera_id for e in train}
    other, _ = io.split_cameras(entries, 0.1, seed=2)
    assert {e.camera_id for e in other} != {e.camera_id for e in train}
    half, rest = io.split_cameras(entries, 0.5, seed=0)
    assert len(half) == 15 and len(rest) == 15
    # The same room name in two areas is two rooms.
    two = [
        io.Entry("x", "office_1", {}, {"area": "area_1"}),
        io.Entry("y", "office_1", {}, {"area": "area_2"}),
    ]
    assert len(io.split_cameras(two, 0.5)[0]) == 2
    with pytest.raises(ValueError, match="fraction"):
        io.split_cameras(entries, 1.5)


def test_split_cameras_keys_rooms_by_area_and_name():
    """Two areas with the same room name are two rooms (Stanford2D3D reuses names).

    office_1 has 3 cameras in area_1 and 1 in area_2; fraction 0.5 per room gives
    round(1.5) = 2 training cameras of 3 in area_1 (one left for testing) and the lone
    camera of area_2 (a single-camera room is training only): 3 train, 1 test, the test
    camera from area_1. Keyed by name alone they would be one room of 4: 2 and 2.

    Planted-bug check: dropping the area from the room key in ``io._room_key``
    (``f"/{item.room}"``) makes this 2 train, 2 test. Verified to fail, then to pass
    once reverted.
    """
    entries = [io.Entry(f"a1-{i}", "office_1", {}, {"area": "area_1"}) for i in range(3)]
    entries.append(io.Entry("a2-0", "office_1", {}, {"area": "area_2"}))
    for seed in range(3):
        train, test = io.split_cameras(entries, 0.5, seed=seed)
        assert sorted(e.meta["area"] for e in train) == ["area_1", "area_1", "area_2"]
        assert [e.meta["area"] for e in test] == ["area_1"]
    # Panoramas (anything with .room, .camera_id and .meta) are keyed the same way.
    pans = [io.Panorama(None, None, e.room, e.camera_id, e.meta) for e in entries]
    train, test = io.split_cameras(pans, 0.5)
    assert len(train) == 3 and [p.meta["area"] for p in test] == ["area_1"]


# ---------------------------------------------------------------- bad input


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        StanfordDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        FolderDataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        OmniScenesDataset(tmp_path / "nowhere")


def test_wrong_layout(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(io.BadFileError, match="no area_"):
        StanfordDataset(tmp_path)
    (tmp_path / "area_1").mkdir()
    with pytest.raises(io.BadFileError, match=r"area_1/pano/rgb: missing"):
        StanfordDataset(tmp_path)
    with pytest.raises(io.BadFileError, match=r"rgb: missing"):
        FolderDataset(tmp_path)
    with pytest.raises(io.BadFileError, match=r"turtlebot_pano: missing"):
        OmniScenesDataset(tmp_path)


def test_empty_dataset(tmp_path, stanford):
    (tmp_path / "empty" / "area_1" / "pano" / "rgb").mkdir(parents=True)
    with pytest.raises(io.BadFileError, match="empty dataset"):
        StanfordDataset(tmp_path / "empty")
    root, _ = stanford
    with pytest.raises(io.BadFileError, match="empty dataset"):
        StanfordDataset(root, room_types=["kitchen"])
    (tmp_path / "f" / "rgb").mkdir(parents=True)
    (tmp_path / "f" / "depth").mkdir()
    with pytest.raises(io.BadFileError, match="empty dataset"):
        FolderDataset(tmp_path / "f")


def test_bad_file_name(tmp_path):
    _write_stanford(tmp_path, "area_1", "office", 1, "f" * 32)
    bad = tmp_path / "area_1" / "pano" / "rgb" / "holiday_rgb.png"
    Image.fromarray(_rgb8()).save(bad)
    with pytest.raises(io.BadFileError, match="holiday_rgb.png: not a Stanford2D3D panorama name"):
        StanfordDataset(tmp_path)
    ds = StanfordDataset(tmp_path, skip_bad=True)
    assert len(ds) == 1 and ds.skipped.count == 1


def test_truncated_png_missing_depth_and_size_mismatch(tmp_path, caplog):
    stems = [_write_stanford(tmp_path, "area_1", "office", k, f"{k:032x}")[0] for k in range(4)]
    pano = tmp_path / "area_1" / "pano"
    data = (pano / "rgb" / f"{stems[0]}_rgb.png").read_bytes()
    (pano / "rgb" / f"{stems[0]}_rgb.png").write_bytes(data[: len(data) // 2])  # truncated
    (pano / "depth" / f"{stems[1]}_depth.png").unlink()  # missing depth
    Image.fromarray(_depth16(H, W + 2)).save(
        pano / "depth" / f"{stems[2]}_depth.png"
    )  # size mismatch
    ds = StanfordDataset(tmp_path, H, W)
    with pytest.raises(io.BadFileError, match=f"{stems[0]}_rgb.png: unreadable or truncated"):
        ds.load(0)
    with pytest.raises(io.BadFileError, match=f"{stems[1]}_depth.png: file not found"):
        ds.load(1)
    with pytest.raises(
        io.BadFileError, match=rf"{stems[2]}_rgb.png: RGB of size \(8, 16\) but depth .*\(8, 18\)"
    ):
        ds.load(2)
    with pytest.raises(io.BadFileError):
        list(ds)
    skipping = StanfordDataset(tmp_path, H, W, skip_bad=True)
    with caplog.at_level(logging.WARNING, logger="jpanocal.data"):
        good = list(skipping)
    assert len(good) == 1 and good[0].camera_id.endswith(stems[3])
    assert skipping.skipped.count == 3 and len(caplog.records) == 3


def test_unreadable_npy_and_wrong_depth_rank(tmp_path):
    root = tmp_path / "f"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    Image.fromarray(_rgb8()).save(root / "rgb" / "a.png")
    (root / "depth" / "a.npy").write_bytes(b"\x93NUMPY garbage")
    Image.fromarray(_rgb8()).save(root / "rgb" / "b.png")
    np.save(root / "depth" / "b.npy", np.zeros((H, W, 2)))
    ds = FolderDataset(root, H, W)
    with pytest.raises(io.BadFileError, match=r"a.npy: unreadable or truncated"):
        ds.load(0)
    with pytest.raises(io.BadFileError, match=r"b.npy: expected depth of shape \(h, w\)"):
        ds.load(1)


# ---------------------------------------------------------------- generic folder


def test_folder_png_with_depth_scale_and_npy(tmp_path):
    root = tmp_path / "f"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_a, rgb_b = _rgb8(), _rgb8()
    Image.fromarray(rgb_a).save(root / "rgb" / "lab__0.png")
    Image.fromarray(rgb_b).save(root / "rgb" / "lab__1.png")
    raw = _depth16()
    Image.fromarray(raw).save(root / "depth" / "lab__0.png")
    metres = RNG.uniform(0.5, 4, (H, W)).astype(np.float32)
    metres[2, 2] = np.nan
    np.save(root / "depth" / "lab__1.npy", metres)
    a, b = list(FolderDataset(root, H, W, depth_scale=1000.0, missing=65535))
    np.testing.assert_array_equal(a.image, rgb_a / np.float32(255))
    np.testing.assert_array_equal(
        a.depth, np.where(raw == 65535, 0, raw / 1000.0).astype(np.float32)
    )
    want = np.where(np.isnan(metres), 0, metres.astype(np.float64) / 1000.0).astype(np.float32)
    np.testing.assert_array_equal(b.depth, want)  # depth_scale applies to .npy too
    assert a.room == b.room == "lab"
    default = list(FolderDataset(root, H, W))
    np.testing.assert_array_equal(default[1].depth, np.where(np.isnan(metres), 0, metres))
    # A missing depth file is a panorama without ground truth, not a bad file (issue 15:
    # depth is optional in a folder; tests/test_own_panoramas.py).
    (root / "depth" / "lab__0.png").unlink()
    missing = FolderDataset(root, H, W).load(0)
    assert missing.depth is None and missing.room == "lab"
    np.testing.assert_array_equal(missing.image, rgb_a / np.float32(255))


# ---------------------------------------------------------------- OmniScenes


LO, HI = np.array([-2.0, -1.5, 0.0]), np.array([3.0, 2.5, 2.7])


def test_depth_from_pointcloud_on_pixel_rays_is_exact():
    h, w = 16, 32
    centre = np.array([0.4, -0.2, 1.2])
    d = rays(h, w)
    depth = box_depth(d, LO, HI, centre)
    world = centre + (depth[..., None] * d).reshape(-1, 3)
    # Farther decoys on the same rays must lose.
    decoys = centre + (1.5 * depth[..., None] * d).reshape(-1, 3)
    cloud = np.concatenate([decoys, world])
    got = depth_from_pointcloud(cloud, np.eye(3), -centre, h, w)
    np.testing.assert_allclose(got, depth, rtol=1e-6)


def test_depth_from_pointcloud_from_a_box_room_cloud_matches_analytic_depth():
    h, w = 64, 128
    # Dense random samples of the six faces (~25 per pixel).
    n = 200_000
    pts = RNG.uniform(LO, HI, (n, 3))
    axis = RNG.integers(0, 3, n)
    side = RNG.integers(0, 2, n)
    pts[np.arange(n), axis] = np.where(side, HI[axis], LO[axis])
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw 90°
    centre = np.array([0.5, 0.3, 1.4])
    t = -R @ centre
    got = depth_from_pointcloud(pts, R, t, h, w)
    covered = got > 0
    assert covered.mean() > 0.85  # polar rows and far walls get few samples
    analytic = box_depth(rays(h, w) @ R, LO, HI, centre)  # camera ray d ↦ world ray Rᵀd
    rel = np.abs(got - analytic)[covered] / analytic[covered]
    # The nearest point anywhere in a pixel's footprint (±1.4°) wins, not the one on the
    # central ray: on a wall seen at incidence θ that is up to ~0.025·tan θ relative.
    assert np.median(rel) < 0.02 and rel.max() < 0.15
    sub = pts[:5000]  # the brute-force oracle loops in Python
    np.testing.assert_allclose(
        depth_from_pointcloud(sub, R, t, 16, 32), zbuffer_depth(sub @ R.T + t, 16, 32), rtol=1e-6
    )


def test_depth_from_pointcloud_tie_rule_is_stable():
    p = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    a = depth_from_pointcloud(p, np.eye(3), np.zeros(3), 4, 8)
    b = depth_from_pointcloud(p[::-1], np.eye(3), np.zeros(3), 4, 8)
    np.testing.assert_array_equal(a, b)
    assert sorted(a[a > 0].tolist()) == [1.0, 2.0]
    with pytest.raises(ValueError, match=r"expected points of shape \(n, 3\)"):
        depth_from_pointcloud(np.zeros((4, 2)), np.eye(3), np.zeros(3), 4, 8)
    with pytest.raises(ValueError, match=r"expected R of shape \(3, 3\)"):
        depth_from_pointcloud(p, np.eye(4), np.zeros(3), 4, 8)


def test_out_of_room_quantile_box():
    pts = RNG.uniform(LO, HI, (2000, 3))
    assert not out_of_room(pts, [0.5, 0.5, 1.3])
    assert out_of_room(pts, [2.95, 0.5, 1.3])  # inside the box, outside its 5–95 % core
    assert out_of_room(pts, [10.0, 0.0, 1.0])


def _write_omni(root, video="pano_lounge_1", frames=3, h=16, w=32):
    (root / "turtlebot_pano" / video).mkdir(parents=True)
    (root / "turtlebot_pose" / video).mkdir(parents=True)
    (root / "pcd").mkdir(exist_ok=True)
    n = 40_000
    pts = RNG.uniform(LO, HI, (n, 3))
    axis = RNG.integers(0, 3, n)
    side = RNG.integers(0, 2, n)
    pts[np.arange(n), axis] = np.where(side, HI[axis], LO[axis])
    cols = RNG.integers(0, 256, (n, 3))
    np.savetxt(
        root / "pcd" / f"{video.split('_')[1]}_{video.split('_')[2]}.txt",
        np.hstack([pts, cols]),
        fmt="%.6f",
    )
    centres = [np.array([0.3 * i, 0.2, 1.3]) for i in range(frames)]
    centres[-1] = np.array([3.5, 0.2, 1.3])  # outside the scanned room
    for i, c in enumerate(centres):
        Image.fromarray(_rgb8(h, w)).save(root / "turtlebot_pano" / video / f"{i:05d}.jpg")
        np.savetxt(
            root / "turtlebot_pose" / video / f"{i:05d}.txt", np.hstack([np.eye(3), c[:, None]])
        )
    return pts, centres


def test_omniscenes_renders_depth_from_the_room_cloud(tmp_path):
    pts, centres = _write_omni(tmp_path)
    ds = OmniScenesDataset(tmp_path, 16, 32)
    assert len(ds) == 3
    for pano, c in zip(ds, centres, strict=True):
        assert pano.room == "lounge_1" and pano.image.shape == (16, 32, 3)
        np.testing.assert_allclose(pano.meta["position"], c, atol=1e-12)
        cloud = read_pointcloud(tmp_path / "pcd" / "lounge_1.txt")  # as written (6 decimals)
        np.testing.assert_array_equal(
            pano.depth, depth_from_pointcloud(cloud, np.eye(3), -c, 16, 32)
        )
        # The file holds 6 decimals: each coordinate within 5e-7 m of the exact cloud,
        # each range within ~1e-6 m; float32 depth rounds ranges of ~3 m at 2.4e-7 m.
        np.testing.assert_allclose(
            pano.depth, depth_from_pointcloud(pts, np.eye(3), -c, 16, 32), atol=1e-5
        )
    R, t = read_pose(tmp_path / "turtlebot_pose" / "pano_lounge_1" / "00001.txt")
    np.testing.assert_allclose(t, -centres[1])
    filtered = OmniScenesDataset(tmp_path, 16, 32, filter_out_of_room=True)
    assert len(filtered) == 2


def test_omniscenes_bad_pose_and_video_name(tmp_path):
    _write_omni(tmp_path, frames=2)
    (tmp_path / "turtlebot_pose" / "pano_lounge_1" / "00000.txt").write_text("1 2 3\n")
    ds = OmniScenesDataset(tmp_path, 16, 32)
    with pytest.raises(io.BadFileError, match=r"00000.txt: expected a 3×4 pose matrix"):
        ds.load(0)
    (tmp_path / "turtlebot_pano" / "oddname").mkdir()
    with pytest.raises(io.BadFileError, match="oddname: video folder name"):
        OmniScenesDataset(tmp_path, 16, 32)
    ds = OmniScenesDataset(tmp_path, 16, 32, skip_bad=True)
    assert len(list(ds)) == 1 and ds.skipped.count == 2


def test_open_dataset_by_name(stanford):
    from jpanocal.data import open_dataset

    root, _ = stanford
    ds = open_dataset("stanford", root, h=H, w=W, scene="small")
    assert len(ds) == 1 and isinstance(ds, StanfordDataset)
    with pytest.raises(ValueError, match="expected kind"):
        open_dataset("matterport", root)
