"""The Pano3D (Matterport3D), 3D60 and Structured3D loaders, and ``--format auto``.

Issue 15 items 3 and 7. Each test writes a tiny tree in the dataset's own layout
(file names as the datasets' own loaders and documentation give them, see the module
docstrings) with known depth, reads it back and compares exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from jpanocal import cli, pipeline
from jpanocal.data import LAYOUTS, LOADERS, detect_layout, exr, io, open_dataset
from jpanocal.data.folder import FolderDataset
from jpanocal.data.omniscenes import OmniScenesDataset
from jpanocal.data.pano3d import Pano3DDataset
from jpanocal.data.stanford import StanfordDataset, file_stem
from jpanocal.data.structured3d import Structured3DDataset
from jpanocal.data.threed60 import ThreeD60Dataset, sample_room

H, W = 16, 32
RNG = np.random.default_rng(3)


def _rgb(path):
    rgb = RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return rgb


def _metres():
    d = RNG.uniform(0.5, 8.0, (H, W)).astype(np.float32)
    d[0, :4] = np.inf  # the hole value of 3D60 and Pano3D
    return d


def _expected(d):
    return np.where(np.isfinite(d), d, 0).astype(np.float32)


def _assert_reads_back(ds, files, n, expected=_expected):
    """``ds`` holds ``n`` panoramas, each with the image and depth written for it
    (``files``: camera id -> (rgb, written depth); ``expected`` maps the written depth to
    the loader's). Returns the panoramas."""
    assert len(ds) == n
    panos = list(ds)
    for pano in panos:
        rgb, d = files[pano.camera_id]
        np.testing.assert_array_equal(pano.image, rgb / np.float32(255))
        np.testing.assert_array_equal(pano.depth, expected(d))
    return panos


# ---------------------------------------------------------------- Pano3D


def _write_pano3d(root, part="M3D_high", buildings=("1LXtFkjw3qL", "2azQ1b91cZZ"), n=2):
    files = {}
    for b in buildings:
        for k in range(n):
            stem = f"{k}_spherical_1"  # as in 1LXtFkjw3qL/85_spherical_1_emission_center_0.png
            folder = root / part / b if part else root / b
            rgb = _rgb(folder / f"{stem}_emission_center_0.png")
            d = _metres()
            exr.write_depth_exr(folder / f"{stem}_depth_center_0.exr", d)
            _rgb(folder / f"{stem}_emission_up_0.png")  # a stereo view: not the centre
            files["/".join(x for x in (part, b, stem) if x)] = (rgb, d)
    return files


def test_pano3d_reads_back_exactly(tmp_path):
    files = _write_pano3d(tmp_path)
    ds = Pano3DDataset(tmp_path, H, W)
    for pano in _assert_reads_back(ds, files, 4):
        assert pano.room == pano.meta["building"] and pano.meta["area"] == "M3D_high"
    assert sorted({p.room for p in ds.entries}) == ["1LXtFkjw3qL", "2azQ1b91cZZ"]
    # root may be the part folder itself; buildings= selects.
    part = Pano3DDataset(tmp_path / "M3D_high", H, W, buildings=["2azQ1b91cZZ"])
    assert [e.camera_id for e in part.entries] == [
        "2azQ1b91cZZ/0_spherical_1",
        "2azQ1b91cZZ/1_spherical_1",
    ]
    assert part.entries[0].meta["area"] == ""


def test_pano3d_missing_depth_and_empty(tmp_path):
    _write_pano3d(tmp_path, n=1)
    (tmp_path / "M3D_high" / "1LXtFkjw3qL" / "0_spherical_1_depth_center_0.exr").unlink()
    ds = Pano3DDataset(tmp_path, H, W)
    with pytest.raises(io.BadFileError, match=r"0_spherical_1_depth_center_0.exr: file not found"):
        ds.load(0)
    skipping = Pano3DDataset(tmp_path, H, W, skip_bad=True)
    assert len(list(skipping)) == 1 and skipping.skipped.count == 1
    with pytest.raises(io.BadFileError, match=r"empty dataset, no <building>/\*_emission_center"):
        Pano3DDataset(tmp_path / "M3D_high" / "1LXtFkjw3qL", H, W)


# ---------------------------------------------------------------- 3D60


def _write_3d60(root, placement_dir="Center_Left_Down", placement="Left_Down"):
    files = {}
    house = "ed1e790a785e4b74b895e41682b2ae881"  # as in 3D60's split files
    for source, samples in (
        ("Matterport3D", [f"10_{house}", f"11_{house}", "3_0b217f59904d4bdf85d35da2cab96347"]),
        ("SunCG", ["oddname"]),
    ):
        for s in samples:
            folder = root / placement_dir / source if placement_dir else root / source
            rgb = _rgb(folder / f"{s}_color_0_{placement}_0.0.png")
            d = _metres()
            exr.write_depth_exr(folder / f"{s}_depth_0_{placement}_0.0.exr", d, channels="RGB")
            files[f"{source}/{s}"] = (rgb, d)
    return files


def test_3d60_reads_back_exactly_and_groups_houses(tmp_path):
    files = _write_3d60(tmp_path)
    _write_3d60(tmp_path, placement_dir="Right", placement="Right")
    ds = ThreeD60Dataset(tmp_path, H, W)
    _assert_reads_back(ds, files, 4)
    rooms = {e.camera_id: e.room for e in ds.entries}
    assert (
        rooms["Matterport3D/10_ed1e790a785e4b74b895e41682b2ae881"]
        == rooms["Matterport3D/11_ed1e790a785e4b74b895e41682b2ae881"]
        == "ed1e790a785e4b74b895e41682b2ae881"
    )
    assert rooms["SunCG/oddname"] == "oddname"
    assert sample_room("12_abc") == "abc" and sample_room("abc_12") == "abc_12"
    right = ThreeD60Dataset(tmp_path, H, W, placement="Right", sources=["SunCG"])
    assert [e.camera_id for e in right.entries] == ["SunCG/oddname"]
    assert right.entries[0].files["depth"].name == "oddname_depth_0_Right_0.0.exr"
    # root may be a placement folder.
    assert len(ThreeD60Dataset(tmp_path / "Center_Left_Down", H, W)) == 4


# ---------------------------------------------------------------- Structured3D


def _write_structured3d(root):
    files = {}
    for scene, rooms in (("scene_00000", ["485142", "490854"]), ("scene_00001", ["7"])):
        for room in rooms:
            pano = root / scene / "2D_rendering" / room / "panorama"
            rgb = _rgb(pano / "full" / "rgb_rawlight.png")
            _rgb(pano / "full" / "rgb_warmlight.png")
            raw = RNG.integers(300, 9000, (H, W)).astype(np.uint16)
            raw[0, :3] = 0  # "a zero value denotes no reading"
            Image.fromarray(raw).save(pano / "full" / "depth.png")
            (pano / "camera_xyz.txt").write_text("1200.0 -350.5 1500.0\n")
            files[f"{scene}/{room}"] = (rgb, raw)
    return files


def test_structured3d_reads_millimetres_exactly(tmp_path):
    files = _write_structured3d(tmp_path)
    ds = Structured3DDataset(tmp_path, H, W)
    for pano in _assert_reads_back(ds, files, 3, lambda raw: (raw / 1000.0).astype(np.float32)):
        assert pano.depth[0, 0] == 0
        np.testing.assert_array_equal(pano.meta["camera_location"], [1.2, -0.3505, 1.5])
        assert pano.room == pano.camera_id.split("/")[0]  # the scene: one panorama per room
    warm = Structured3DDataset(tmp_path, H, W, lighting="warm", scenes=["scene_00001"])
    assert [e.camera_id for e in warm.entries] == ["scene_00001/7"]
    with pytest.raises(io.BadFileError, match=r"empty dataset.*panorama/simple/rgb_rawlight"):
        Structured3DDataset(tmp_path, H, W, configuration="simple")


def test_structured3d_8bit_depth_is_refused(tmp_path):
    _write_structured3d(tmp_path)
    path = tmp_path / "scene_00001" / "2D_rendering" / "7" / "panorama" / "full" / "depth.png"
    Image.fromarray(RNG.integers(0, 256, (H, W), dtype=np.uint8)).save(path)
    ds = Structured3DDataset(tmp_path, H, W)
    with pytest.raises(
        io.BadFileError, match=r"depth.png: 8-bit grey depth PNG \(mode L\) refused"
    ):
        ds.load(2)


# ---------------------------------------------------------------- --format auto


def _write_stanford(root):
    stem = file_stem("a" * 32, "office", 1)
    _rgb(root / "area_1" / "pano" / "rgb" / f"{stem}_rgb.png")
    (root / "area_1" / "pano" / "depth").mkdir(parents=True)
    raw = RNG.integers(300, 3000, (H, W)).astype(np.uint16)
    Image.fromarray(raw).save(root / "area_1" / "pano" / "depth" / f"{stem}_depth.png")


def _write_omniscenes(root, split="turtlebot"):
    video = root / f"{split}_pano" / "pano_lounge_1"
    _rgb(video / "00000.jpg")
    (root / f"{split}_pose" / "pano_lounge_1").mkdir(parents=True)
    np.savetxt(root / f"{split}_pose" / "pano_lounge_1" / "00000.txt", np.eye(3, 4))
    (root / "pcd").mkdir()
    pts = RNG.uniform(-2, 2, (500, 3))
    np.savetxt(root / "pcd" / "lounge_1.txt", pts)


def _write_folder(root):
    _rgb(root / "rgb" / "a.png")
    (root / "depth").mkdir()
    np.save(root / "depth" / "a.npy", _metres())


WRITERS = {
    "stanford": (_write_stanford, StanfordDataset),
    "omniscenes": (_write_omniscenes, OmniScenesDataset),
    "pano3d": (_write_pano3d, Pano3DDataset),
    "3d60": (_write_3d60, ThreeD60Dataset),
    "structured3d": (_write_structured3d, Structured3DDataset),
    "folder": (_write_folder, FolderDataset),
}


@pytest.mark.parametrize("layout", LAYOUTS)
def test_auto_recognises_each_layout(tmp_path, layout):
    write, cls = WRITERS[layout]
    write(tmp_path)
    assert detect_layout(tmp_path) == layout
    ds = open_dataset("auto", tmp_path, h=H, w=W)
    assert type(ds) is cls
    pano = next(iter(ds))
    assert pano.image.shape == (H, W, 3) and pano.depth.shape == (H, W)


def test_auto_variants_of_the_roots(tmp_path):
    _write_pano3d(tmp_path / "p", part="")  # root = a part folder
    assert detect_layout(tmp_path / "p") == "pano3d"
    _write_3d60(tmp_path / "t", placement_dir="")  # root = a placement folder
    assert detect_layout(tmp_path / "t") == "3d60"


def test_auto_on_an_unrecognised_tree_lists_what_it_looked_for(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    Image.fromarray(RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(tmp_path / "x.png")
    with pytest.raises(ValueError) as e:
        detect_layout(tmp_path)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and "unrecognised dataset layout" in msg
    for needle in (
        "area_*",
        "_pano/ + pcd/",
        "_emission_center_0.png",
        "_Left_Down_0.0.png",
        "scene_*/2D_rendering",
        "rgb/*.png",
        "--format",
    ):
        assert needle in msg, needle
    argv = ["evaluate", "--data", str(tmp_path), "--height", "32", "--width", "64"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unrecognised dataset layout" in err[0], err


def test_format_auto_is_the_default_and_a_named_format_still_works(tmp_path):
    """Before: --format defaulted to folder, and a Stanford tree failed with rgb: missing."""
    assert pipeline.DataConfig().fmt == "auto" and "auto" in LOADERS
    args = cli.build_parser().parse_args(["calibrate"])
    assert args.format == "auto"
    _write_stanford(tmp_path)
    pans = pipeline.load_panoramas(pipeline.DataConfig(data=str(tmp_path)), progress=False)
    assert len(pans) == 1 and pans[0].meta["dataset"] == "stanford2d3d"
    with pytest.raises(io.BadFileError, match="rgb: missing"):
        pipeline.load_panoramas(
            pipeline.DataConfig(data=str(tmp_path), fmt="folder"), progress=False
        )


def test_omniscenes_split_is_its_own_flag(tmp_path):
    """OmniScenes' split (``--omniscenes-split``) is apart from ``--split``, the offline
    training fraction; a missing split lists the ones there."""
    _write_omniscenes(tmp_path, split="handheld")
    args = cli.build_parser().parse_args(
        ["calibrate", "--omniscenes-split", "handheld", "--split", "0.5"]
    )
    _, calib, data = cli.calibrate_configs(args)
    assert data.omniscenes_split == "handheld" and calib.split == 0.5
    pans = pipeline.load_panoramas(data.replace(data=str(tmp_path)), progress=False)
    assert len(pans) == 1 and pans[0].meta["split"] == "handheld"
    with pytest.raises(io.BadFileError, match=r"turtlebot_pano: missing.*splits here: handheld"):
        pipeline.load_panoramas(pipeline.DataConfig(data=str(tmp_path)), progress=False)


def test_depth_range_flags_reach_the_loader(tmp_path):
    d = np.tile(np.linspace(0.2, 12.0, W, dtype=np.float32), (H, 1))
    _rgb(tmp_path / "rgb" / "a.png")
    (tmp_path / "depth").mkdir()
    np.save(tmp_path / "depth" / "a.npy", d)
    flags = ["--data", str(tmp_path), "--min-depth", "1", "--max-depth", "8"]
    args = cli.build_parser().parse_args(["evaluate", *flags, "--height", "64"])
    data = cli._data_config(args)
    assert (data.min_depth, data.max_depth) == (1.0, 8.0)
    (pano,) = pipeline.load_panoramas(data, progress=False)
    want = np.where((d >= 1) & (d <= 8), d, 0)
    # Read at 64×128: nearest resizing repeats each pixel 4× in each direction.
    np.testing.assert_array_equal(pano.depth, np.repeat(np.repeat(want, 4, 0), 4, 1))
    bad = cli.main(["evaluate", *flags[:2], "--min-depth", "9", "--max-depth", "8"])
    assert bad == 2
