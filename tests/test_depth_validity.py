"""Depth files: the one validity rule, EXR depth, unusable dtypes, 8-bit PNGs, size limits.

Issue 15 items 3 and 4, issue 18 case 13. Every fixture is written by the test itself
(16×32 panoramas), with a known depth array read back and compared exactly.
"""

from __future__ import annotations

import logging
import struct
import sys
import zlib

import numpy as np
import pytest
from PIL import Image

from jpanocal import cli, pipeline
from jpanocal.calibrate.evaluate import image_metrics, summarize
from jpanocal.data import exr, io, validity
from jpanocal.data.folder import FolderDataset

H, W = 16, 32
RNG = np.random.default_rng(7)


def _rgb(h=H, w=W):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _folder(root, depths: dict, *, rgb_size=(H, W)):
    """``root/rgb/<stem>.png`` and ``root/depth/<stem><ext>`` from ``{stem<ext>: array}``;
    returns the RGB arrays by stem."""
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    rgbs = {}
    for name, depth in depths.items():
        stem, _, ext = name.rpartition(".")
        rgbs[stem] = _rgb(*rgb_size)
        Image.fromarray(rgbs[stem]).save(root / "rgb" / f"{stem}.png")
        path = root / "depth" / name
        if ext == "npy":
            np.save(path, depth)
        elif ext == "exr":
            exr.write_depth_exr(path, depth)
        else:
            Image.fromarray(depth).save(path)
    return rgbs


def _metres(h=H, w=W):
    return RNG.uniform(0.5, 6.0, (h, w)).astype(np.float32)


# ---------------------------------------------------------------- the rule


def test_validity_rule_on_known_values():
    d = np.array([[0.0, -1.0, np.nan, np.inf, -np.inf, 1e10, 1e30, 1e300, 0.05, 0.5, 1000.0]])
    want = np.array([[0, 0, 0, 0, 0, 0, 0, 0, 0.05, 0.5, 1000.0]], np.float32)
    np.testing.assert_array_equal(validity.clean_depth(d), want)
    narrow = validity.clean_depth(d, min_depth=0.1, max_depth=10.0)
    np.testing.assert_array_equal(narrow, np.where(want == 0.05, 0, np.where(want > 10, 0, want)))
    assert validity.clean_depth(d).dtype == np.float32
    np.testing.assert_array_equal(validity.valid_depth(d), want > 0)


@pytest.mark.parametrize(
    "lo, hi, needle",
    [
        (-1.0, 10.0, "--min-depth to be finite and >= 0"),
        (0.0, float("nan"), "--max-depth to be finite"),
        (5.0, 5.0, "--min-depth < --max-depth"),
        (0.0, "ten", "--max-depth to be a number"),
    ],
)
def test_bad_depth_range_is_refused(tmp_path, lo, hi, needle):
    _folder(tmp_path, {"a.npy": _metres()})
    with pytest.raises(ValueError, match=needle):
        FolderDataset(tmp_path, H, W, min_depth=lo, max_depth=hi)


def test_holes_and_huge_values_in_npy_are_invalid(tmp_path):
    """1e10 hole codes and 1e30 m were scored (capped at 10 m) before; now they are 0."""
    d = _metres()
    d[0, :5] = 1e10
    d[1, :3] = 1e30
    d[2, 0] = np.inf
    _folder(tmp_path, {"a.npy": d})
    (pano,) = FolderDataset(tmp_path, H, W)
    want = d.copy()
    want[0, :5] = want[1, :3] = want[2, 0] = 0
    np.testing.assert_array_equal(pano.depth, want)
    # Their metrics are those of the remaining pixels: a perfect prediction scores 0.
    m = image_metrics(np.where(want > 0, want, 1.0), pano.depth)
    assert m["mae"] == 0.0 and m["count"] == want.size - 9


def test_min_and_max_depth_select_the_valid_range(tmp_path):
    d = np.tile(np.linspace(0.2, 12.0, W, dtype=np.float32), (H, 1))
    _folder(tmp_path, {"a.npy": d})
    (pano,) = FolderDataset(tmp_path, H, W, min_depth=1.0, max_depth=8.0)
    np.testing.assert_array_equal(pano.depth, np.where((d >= 1.0) & (d <= 8.0), d, 0))


def test_a_file_without_valid_depth_warns_and_leaves_the_means(tmp_path, caplog):
    """An all-NaN depth file used to make a dataset's means NaN; now it warns, has no
    ground truth, and the mean is that of the other panoramas."""
    good = _metres()
    _folder(tmp_path, {"a_good.npy": good, "b_nan.npy": np.full((H, W), np.nan, np.float32)})
    with caplog.at_level(logging.WARNING, logger="jpanocal.data"):
        pans = list(FolderDataset(tmp_path, H, W))
    assert [p.depth is None for p in pans] == [False, True]
    assert pans[1].meta["depth_invalid"] is True
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 1 and "b_nan.npy: no valid depth pixel" in warned[0]
    pred = good * 1.1
    rows = [image_metrics(pred, p.depth) if p.depth is not None else {} for p in pans]
    means = summarize(rows)
    assert means["images"] == 1 and np.isfinite(means["mae"])
    assert means["mae"] == pytest.approx(float(np.mean(np.abs(good - pred))), rel=1e-6)


def test_evaluate_skips_a_file_without_valid_depth(tmp_path, capsys):
    """End to end: ``jpanocal evaluate`` scores the good panorama only, never NaN; with
    nothing valid left it says so in one line."""
    _folder(tmp_path / "d", {"a.npy": _metres(), "b.npy": np.full((H, W), 1e10, np.float32)})
    data = pipeline.DataConfig(data=str(tmp_path / "d"), h=H * 2, w=W * 2)
    s = pipeline.run_evaluate(["synthetic-small"], data=data, out=None, progress=False)
    r = s["results"]["synthetic-small"]
    assert s["n_panoramas"] == 1 and r["images"] == 1 and np.isfinite(r["mae"])
    _folder(tmp_path / "bad", {"b.npy": np.full((H, W), np.nan, np.float32)})
    argv = ["evaluate", "--data", str(tmp_path / "bad"), "--height", "32", "--width", "64"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("no panoramas with ground-truth depth to evaluate"), err


# ---------------------------------------------------------------- PNG depth


def test_8bit_depth_png_is_refused_naming_the_16bit_formats(tmp_path):
    grey = RNG.integers(1, 256, (H, W), dtype=np.uint8)
    _folder(tmp_path, {"a.png": grey})
    with pytest.raises(
        io.BadFileError, match=r"a.png: 8-bit grey depth PNG \(mode L\) refused"
    ) as e:
        FolderDataset(tmp_path, H, W).load(0)
    assert "16-bit" in str(e.value) and ".npy" in str(e.value) and ".exr" in str(e.value)
    Image.fromarray(_rgb()).save(tmp_path / "depth" / "a.png")  # an RGB "depth" image
    with pytest.raises(io.BadFileError, match=r"colour depth PNG \(mode RGB\) refused"):
        FolderDataset(tmp_path, H, W).load(0)
    ok = FolderDataset(tmp_path, H, W, skip_bad=True)
    assert list(ok) == [] and ok.skipped.count == 1


def test_16bit_png_in_millimetres_reads_back_exactly(tmp_path):
    raw = RNG.integers(1, 65535, (H, W)).astype(np.uint16)
    _folder(tmp_path, {"a.png": raw})
    (pano,) = FolderDataset(tmp_path, H, W)
    np.testing.assert_array_equal(pano.depth, (raw / 1000.0).astype(np.float32))


def test_missing_depth_names_the_accepted_extensions(tmp_path, caplog):
    """A missing depth file is a panorama without ground truth (issue 15 item 1,
    tests/test_own_panoramas.py); the warning says which names and formats were
    looked for, in case the file is there under another extension."""
    _folder(tmp_path, {"a.npy": _metres(), "b.npy": _metres()})
    (tmp_path / "depth" / "a.npy").unlink()
    with caplog.at_level(logging.WARNING, logger="jpanocal.data"):
        ds = FolderDataset(tmp_path, H, W)
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "1 of 2 panoramas have no depth file" in msg and "a{.png|.npy|.exr}" in msg
    assert "16-bit" in msg and ds.load(0).depth is None
    (tmp_path / "depth" / "b.npy").unlink()
    (tmp_path / "depth").rmdir()
    assert [p.depth for p in FolderDataset(tmp_path, H, W)] == [None, None]  # RGB only


# ---------------------------------------------------------------- EXR depth


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
@pytest.mark.parametrize("channels", ["Y", "RGB"])
def test_exr_depth_reads_back_exactly(tmp_path, dtype, channels):
    d = _metres().astype(dtype)
    d[0, 0] = np.inf  # 3D60's and Pano3D's hole value
    d[0, 1] = np.nan
    path = exr.write_depth_exr(tmp_path / "d.exr", d, channels=channels, dtype=dtype)
    got = exr.read_depth_exr(path)
    want = np.where(np.isfinite(d), d, 0).astype(np.float32)  # float16 → float32 is exact
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.float32


def test_exr_in_the_folder_loader(tmp_path):
    d = _metres()
    d[3, 3] = np.inf
    rgbs = _folder(tmp_path, {"room__0.exr": d})
    (pano,) = FolderDataset(tmp_path, H, W)
    np.testing.assert_array_equal(pano.depth, np.where(np.isfinite(d), d, 0))
    np.testing.assert_array_equal(pano.image, rgbs["room__0"] / np.float32(255))
    assert pano.room == "room"


def test_exr_with_unequal_rgb_or_other_channels_is_refused(tmp_path):
    import OpenEXR

    d = _metres()
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(hdr, {"R": d, "G": d * 2, "B": d}).write(str(tmp_path / "rgb.exr"))
    with pytest.raises(io.BadFileError, match=r"rgb.exr: expected a depth EXR with equal R, G"):
        exr.read_depth_exr(tmp_path / "rgb.exr")
    OpenEXR.File(hdr, {"Z": d, "V": d}).write(str(tmp_path / "two.exr"))
    with pytest.raises(io.BadFileError, match=r"two.exr: .*got channels \['V', 'Z'\]"):
        exr.read_depth_exr(tmp_path / "two.exr")
    OpenEXR.File(hdr, {"Y": (d * 100).astype(np.uint32)}).write(str(tmp_path / "uint.exr"))
    with pytest.raises(io.BadFileError, match=r"uint.exr: expected a HALF or FLOAT"):
        exr.read_depth_exr(tmp_path / "uint.exr")


def test_truncated_and_garbage_exr_are_one_line(tmp_path):
    path = exr.write_depth_exr(tmp_path / "d.exr", _metres())
    data = path.read_bytes()
    (tmp_path / "t.exr").write_bytes(data[: len(data) // 2])
    (tmp_path / "g.exr").write_bytes(b"not an exr at all")
    for name in ("t.exr", "g.exr"):
        with pytest.raises(io.BadFileError, match=rf"{name}: unreadable or truncated EXR") as e:
            exr.read_depth_exr(tmp_path / name)
        assert len(str(e.value).splitlines()) == 1


def test_exr_without_the_bindings_says_how_to_install_them(tmp_path, monkeypatch):
    path = exr.write_depth_exr(tmp_path / "d.exr", _metres())
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # import OpenEXR → ImportError
    with pytest.raises(ImportError, match=r"d.exr: reading EXR depth needs .*OpenEXR>=3\.3"):
        exr.read_depth_exr(path)


# ---------------------------------------------------------------- unusable .npy


@pytest.mark.parametrize(
    "array",
    [
        np.zeros((H, W), [("depth", "f4"), ("conf", "f4")]),  # structured: TypeError before
        np.full((H, W), "1.5"),  # string: an error without the file name before
        np.zeros((H, W), bool),
        np.zeros((H, W), np.complex64),
        np.zeros((H, W), "datetime64[s]"),
    ],
    ids=["structured", "string", "bool", "complex", "datetime"],
)
def test_unreadable_npy_dtype_is_one_line_naming_the_file(tmp_path, array):
    _folder(tmp_path, {"a.npy": array})
    ds = FolderDataset(tmp_path, H, W)
    with pytest.raises(io.BadFileError, match=r"a.npy: unreadable depth dtype") as e:
        ds.load(0)
    assert len(str(e.value).splitlines()) == 1
    skipping = FolderDataset(tmp_path, H, W, skip_bad=True)
    assert list(skipping) == [] and skipping.skipped.count == 1


def test_object_npy_is_refused_without_unpickling(tmp_path):
    np.save(tmp_path / "o.npy", np.array([[1.0, None]], dtype=object), allow_pickle=True)
    with pytest.raises(io.BadFileError, match=r"o.npy: unreadable or truncated .npy"):
        io.read_depth_npy(tmp_path / "o.npy")


def test_integer_and_float16_npy_are_metres(tmp_path):
    d16 = _metres().astype(np.float16)
    np.save(tmp_path / "f16.npy", d16)
    np.testing.assert_array_equal(io.read_depth_npy(tmp_path / "f16.npy"), d16.astype(np.float32))
    mm = RNG.integers(1, 9000, (H, W)).astype(np.uint16)
    np.save(tmp_path / "mm.npy", mm)
    got = io.read_depth_npy(tmp_path / "mm.npy", scale=1000.0)
    np.testing.assert_array_equal(got, (mm / 1000.0).astype(np.float32))


# ---------------------------------------------------------------- size limits


def _png_bomb(path, w=20000, h=10000):
    """A valid 8-bit grey PNG of w×h black pixels, ~200 kB on disk, 200 MB decoded."""

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    c = zlib.compressobj(9)
    row = bytes(w + 1)  # filter byte + w zero pixels
    idat = b"".join([*(c.compress(row) for _ in range(h)), c.flush()])
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")
    )
    return path


@pytest.fixture(scope="module")
def bomb_folder(tmp_path_factory):
    """A folder with one good panorama (``a``) and a 20000×10000 RGB PNG bomb (``b``)."""
    root = tmp_path_factory.mktemp("bomb")
    _folder(root, {"a.npy": _metres(), "b.npy": _metres()})
    _png_bomb(root / "rgb" / "b.png")
    return root


def test_decompression_bomb_is_one_line_and_skippable(bomb_folder):
    ds = FolderDataset(bomb_folder, H, W)
    with pytest.raises(io.BadFileError) as e:
        ds.load(1)
    msg = str(e.value)
    assert "b.png: image of 200000000 pixels is beyond the limit of" in msg
    assert len(msg.splitlines()) == 1
    skipping = FolderDataset(bomb_folder, H, W, skip_bad=True)
    assert [p.camera_id for p in skipping] == ["a"] and skipping.skipped.count == 1


def test_decompression_bomb_through_the_cli(bomb_folder, capsys):
    """Before: a DecompressionBombError traceback, even with --skip-bad."""
    argv = ["evaluate", "--data", str(bomb_folder), "--height", "32", "--width", "64"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()  # the progress bar, then the error
    assert err[-1].startswith("jpanocal evaluate: error: ") and "Traceback" not in str(err)
    assert "b.png: image of 200000000 pixels" in err[-1], err
    assert cli.main([*argv, "--skip-bad"]) == 0
    assert "1 panoramas" in capsys.readouterr().out


def test_size_limit_applies_to_every_reader(tmp_path, monkeypatch):
    monkeypatch.setattr(io, "MAX_PIXELS", H * W - 1)  # one pixel short of the fixtures
    _folder(tmp_path, {"a.npy": _metres()})
    exr.write_depth_exr(tmp_path / "d.exr", _metres())
    Image.fromarray(RNG.integers(1, 9000, (H, W)).astype(np.uint16)).save(tmp_path / "d.png")
    with pytest.raises(io.BadFileError, match=rf"a.png: image of {W}×{H} pixels is beyond"):
        io.read_rgb(tmp_path / "rgb" / "a.png")
    with pytest.raises(io.BadFileError, match=rf"a.npy: image of {W}×{H} pixels is beyond"):
        io.read_depth_npy(tmp_path / "depth" / "a.npy")
    with pytest.raises(io.BadFileError, match=rf"d.exr: EXR of {W}×{H} pixels is beyond"):
        exr.read_depth_exr(tmp_path / "d.exr")
    with pytest.raises(io.BadFileError, match=rf"d.png: image of {W}×{H} pixels is beyond"):
        io.read_depth_png(tmp_path / "d.png")
