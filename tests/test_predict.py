"""``jpanocal predict`` and ``jpanocal.predict``: depth files for a folder of panoramas."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from jpanocal import calibrate as C
from jpanocal import cli, equirect, pipeline
from jpanocal import predict as P
from jpanocal.data import io, synthetic
from jpanocal.models import save_pretrained
from jpanocal.models.unet import create_model, init_variables

H, W = 32, 64
ROOT = Path(__file__).resolve().parents[1]


def read_ply(path: Path) -> np.ndarray:
    """An independent reader: parse the ASCII header, then read the declared binary
    little-endian vertex layout with ``np.frombuffer``."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    types = {"float": "<f4", "uchar": "u1"}
    count, fields = None, []
    for ln in lines:
        words = ln.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words[0] == "property":
            fields.append((words[2], types[words[1]]))
    vertices = np.frombuffer(raw[end:], dtype=np.dtype(fields), count=count)
    assert end + vertices.nbytes == len(raw)  # nothing after the declared vertices
    return vertices


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Three 32×64 panoramas in a flat folder (one a JPEG) and a tiny UNet checkpoint
    whose meta says 32×64, run once through ``jpanocal predict --ply``."""
    root = tmp_path_factory.mktemp("predict")
    pans = synthetic.make_panoramas(
        "source", n_rooms=1, cameras_per_room=3, h=H, w=W, seed=0, samples=1
    )
    folder = root / "flat"
    names = ["pano0.png", "pano1.png", "pano2.jpg"]
    for name, p in zip(names, pans, strict=True):
        io.write_rgb(folder / name, p.image)
    model = create_model("tiny")
    variables = init_variables(jax.random.key(0), model, h=H, w=W)
    # A random-init UNet predicts at most a few cm; scale its head (bias 0) so that the
    # depth spans metres (up to ~20 m here), with ~half the pixels at 0 (the ReLU's
    # negative side: invalid), which the point cloud must leave out.
    head = variables["params"]["pred"]
    head["kernel"] = np.asarray(head["kernel"]) * 500.0
    ck = save_pretrained(root / "ck", model, variables, {"h": H, "w": W})
    out = root / "out"
    argv = ["predict", "--data", str(folder), "--checkpoint", str(ck), "--out", str(out)]
    assert cli.main([*argv, "--batch-size", "2", "--ply"]) == 0
    paths = [folder / n for n in names]
    return {"root": root, "folder": folder, "paths": paths, "ck": str(ck), "out": out}


def _reference(world, paths, *, batch_size=2):
    """``predict_sharded`` on the same images, resized as ``predict`` resizes them.

    Bitwise equality needs the same batch size: another chunk shape is another XLA
    program, whose float32 results differ in the last bits (~1e-6 relative)."""
    model, variables, _ = pipeline.load_model(world["ck"])
    images = np.stack([io.resize_rgb(io.read_rgb(p), H, W) for p in paths])
    return images, C.predict_sharded(model, variables, images, batch_size=batch_size)


def test_npy_is_predict_sharded_exactly(world):
    images, ref = _reference(world, world["paths"])
    for p, want in zip(world["paths"], ref, strict=True):
        got = np.load(world["out"] / f"{p.stem}_depth.npy")
        assert got.dtype == np.float32 and got.shape == (H, W)
        # Same program (one compiled chunk of 2, the third panorama padded), same inputs.
        np.testing.assert_array_equal(got, want)
    valid = ref > 0
    assert 0.05 < valid.mean() < 0.95 and ref.max() > 1.0  # both kinds of pixel occur


def test_png_round_trips_to_the_npy_within_quantisation(world):
    for p in world["paths"]:
        d = np.load(world["out"] / f"{p.stem}_depth.npy")
        back = io.read_depth_png(world["out"] / f"{p.stem}_depth.png")
        with Image.open(world["out"] / f"{p.stem}_depth.png") as im:
            assert im.mode == "I;16"
        # Stored as round(d · 512) in uint16: each value is off by at most half a unit,
        # 1/1024 m (plus float32 rounding of d itself). Invalid depth (0) is stored as
        # 65535 and reads back as 0; a valid depth below 1/1024 m rounds to 0 and reads
        # back as 0 too, which is also within the bound.
        assert d.max() < 65534 / 512
        np.testing.assert_allclose(back, d, rtol=0, atol=0.5 / 512 + 1e-6)
        assert np.all(back[d == 0] == 0)


def test_ply_holds_the_valid_points_and_the_image_colours(world):
    images, _ = _reference(world, world["paths"])
    for p, image in zip(world["paths"], images, strict=True):
        d = np.load(world["out"] / f"{p.stem}_depth.npy")
        v = read_ply(world["out"] / f"{p.stem}.ply")
        valid = d > 0
        assert len(v) == valid.sum()
        pts = np.stack([v["x"], v["y"], v["z"]], -1)
        np.testing.assert_array_equal(pts, np.asarray(equirect.backproject(d))[valid])
        # The 32×64 inputs are at the model's size, so the colours are the file's own
        # 8-bit pixels (the JPEG's as decoded).
        with Image.open(p) as im:
            rgb = np.asarray(im.convert("RGB"))
        np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], -1), rgb[valid])
        np.testing.assert_array_equal(rgb, np.round(image * 255).astype(np.uint8))


def test_predict_json_records_the_run(world):
    s = json.loads((world["out"] / "predict.json").read_text())
    assert s["checkpoint"] == world["ck"] and s["size"] == [H, W] == s["native_size"]
    assert s["batch_size"] == 2 and {"jax", "flax", "jpanocal"} <= set(s["versions"])
    assert s["depth_png"]["units_per_metre"] == 512 and s["depth_png"]["missing"] == 65535
    assert [f["input"] for f in s["files"]] == [str(p) for p in world["paths"]]
    for f in s["files"]:
        assert f["input_size"] == [H, W] and Path(f["npy"]).is_file() and Path(f["ply"]).is_file()
        assert 0 < f["valid_fraction"] < 1 and f["points"] == round(f["valid_fraction"] * H * W)
    assert s["seconds"]["total"] >= s["seconds"]["predict"] > 0


def test_single_image_is_resized_to_the_model_size(world, tmp_path):
    """One 64×128 image path: depth at the checkpoint's 32×64, equal to predict_sharded
    on the image resized by ``io.resize_rgb`` (at the default batch size, 4); no PLY
    without ``--ply``."""
    big = synthetic.make_panoramas(
        "source", n_rooms=1, cameras_per_room=1, h=2 * H, w=2 * W, seed=1, samples=1
    )[0]
    path = tmp_path / "big.png"
    io.write_rgb(path, big.image)
    out = tmp_path / "out"
    argv = ["predict", "--data", str(path), "--checkpoint", world["ck"], "--out", str(out)]
    assert cli.main(argv) == 0
    _, ref = _reference(world, [path], batch_size=4)
    np.testing.assert_array_equal(np.load(out / "big_depth.npy"), ref[0])
    s = json.loads((out / "predict.json").read_text())
    assert s["files"][0]["input_size"] == [2 * H, 2 * W] and s["files"][0]["ply"] is None
    assert sorted(p.name for p in out.iterdir()) == [
        "big_depth.npy",
        "big_depth.png",
        "predict.json",
    ]


def test_allow_aspect_resamples_and_overwrite_guards_an_earlier_run(world, tmp_path, capsys):
    # A 48×64 image (not 2:1) is refused without --allow-aspect (test below) and, with
    # it, resampled to the checkpoint's 32×64 exactly as io.resize_rgb does.
    odd = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=H, w=W, seed=2)[0]
    path = tmp_path / "odd.png"
    io.write_rgb(path, io.resize_rgb(odd.image, 48, W))
    out = tmp_path / "out"
    argv = ["predict", "--data", str(path), "--checkpoint", world["ck"], "--out", str(out)]
    assert cli.main([*argv, "--allow-aspect"]) == 0
    assert "1 panorama(s) are not 2:1 and are resampled" in capsys.readouterr().out
    _, ref = _reference(world, [path], batch_size=4)
    np.testing.assert_array_equal(np.load(out / "odd_depth.npy"), ref[0])
    assert json.loads((out / "predict.json").read_text())["files"][0]["input_size"] == [48, W]
    # The same --out again: refused in one line, nothing rewritten; --overwrite replaces.
    before = (out / "predict.json").stat().st_mtime_ns
    capsys.readouterr()
    assert cli.main([*argv, "--allow-aspect"]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds an earlier predict run" in err and len(err.splitlines()) == 1, err
    assert (out / "predict.json").stat().st_mtime_ns == before
    assert cli.main([*argv, "--allow-aspect", "--overwrite"]) == 0
    np.testing.assert_array_equal(np.load(out / "odd_depth.npy"), ref[0])


def test_list_images_layouts(tmp_path):
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in ("b.JPG", "a.png", "c.jpeg", "notes.txt"):
        (flat / name).write_bytes(b"")
    assert [p.name for p in P.list_images(flat)] == ["a.png", "b.JPG", "c.jpeg"]
    assert P.list_images(flat / "a.png") == [flat / "a.png"]
    # The folder layout: rgb/ is used (not a stray preview next to it), depth/ is ignored.
    lay = tmp_path / "layout"
    (lay / "rgb").mkdir(parents=True)
    (lay / "depth").mkdir()
    for p in (lay / "rgb" / "x.png", lay / "depth" / "x.png", lay / "preview.png"):
        p.write_bytes(b"")
    assert P.list_images(lay) == [lay / "rgb" / "x.png"]
    (flat / "a.jpg").write_bytes(b"")
    with pytest.raises(ValueError, match="share the stem 'a'"):
        P.list_images(flat)
    with pytest.raises(ValueError, match="expected an image"):
        P.list_images(flat / "notes.txt")


def test_sizes_and_point_cloud_helpers():
    assert P.native_size({"h": 64, "w": 128}) == (64, 128)
    assert P.native_size({}) == P.native_size(None) == P.DEFAULT_SIZE == (128, 256)
    assert P.resolve_size({"h": 64, "w": 128}, h=None, w=None) == (64, 128)
    assert P.resolve_size(None, h=None, w=None) == (128, 256)
    assert P.resolve_size(None, h=64, w=None) == (64, 128)
    assert P.resolve_size(None, h=None, w=256) == (128, 256)
    with pytest.raises(ValueError, match="2:1"):
        P.resolve_size(None, h=64, w=64)
    # point_cloud keeps the valid pixels only (0, negative, NaN are invalid), row-major.
    d = np.full((4, 8), 2.0, np.float32)
    d[0, 0], d[1, 2], d[3, 7] = 0.0, -1.0, np.nan
    img = np.random.default_rng(0).uniform(0, 1, (4, 8, 3)).astype(np.float32)
    pts, cols = P.point_cloud(d, img)
    ok = np.isfinite(d) & (d > 0)
    assert pts.shape == (29, 3) and cols.dtype == np.uint8
    np.testing.assert_allclose(np.linalg.norm(pts, axis=-1), 2.0, rtol=1e-6)
    np.testing.assert_array_equal(cols, np.round(img[ok] * 255).astype(np.uint8))


def test_write_ply_layout(tmp_path):
    pts = np.asarray([[1.5, -2.0, 0.25], [0.0, 0.0, 3.0]], np.float32)
    cols = np.asarray([[255, 0, 7], [1, 2, 3]], np.uint8)
    v = read_ply(P.write_ply(tmp_path / "two.ply", pts, cols))
    assert v.dtype.names == ("x", "y", "z", "red", "green", "blue")
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], -1), pts)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], -1), cols)
    assert len(read_ply(P.write_ply(tmp_path / "none.ply", pts[:0], cols[:0]))) == 0
    with pytest.raises(ValueError, match="dtype uint8"):
        P.write_ply(tmp_path / "bad.ply", pts, cols.astype(np.float32))


def _bad_inputs(tmp_path: Path) -> dict[str, Path]:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    square = tmp_path / "square"
    io.write_rgb(square / "sq.png", np.zeros((32, 32, 3), np.float32))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "bad.png").write_text("not a png")
    return {"missing": tmp_path / "nope", "empty": empty, "square": square, "broken": broken}


@pytest.mark.parametrize(
    "case, needle",
    [
        ("missing", "no such image or folder"),
        ("empty", "no images found in"),
        ("square", "expected a 2:1 equirectangular panorama"),
        ("broken", "bad.png: unreadable image"),
    ],
)
def test_bad_input_is_one_line_exit_2(world, tmp_path, capsys, case, needle):
    data = _bad_inputs(tmp_path)[case]
    argv = ["predict", "--data", str(data), "--checkpoint", world["ck"]]
    assert cli.main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jpanocal predict: error: ") and needle in err, err
    assert len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()  # found before anything is written


def test_bad_size_flag_is_one_line(world, tmp_path, capsys):
    argv = ["predict", "--data", str(world["folder"]), "--checkpoint", world["ck"]]
    assert cli.main([*argv, "--height", "48", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "divisible by 32" in err and len(err.splitlines()) == 1, err


def test_subprocess_missing_folder_has_no_traceback(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "jpanocal.cli", "predict", "--data", str(tmp_path / "nope")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"jpanocal predict: error: no such image or folder: {tmp_path / 'nope'}"
    ]
