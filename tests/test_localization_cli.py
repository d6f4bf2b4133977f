"""``jpanocal localize QUERY REF REF_DEPTH`` end to end on files written here."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from _localization_rooms import REF, H, W, render, textured_room

from jpanocal import cli, poses
from jpanocal.apps import localization as L
from jpanocal.data import io

FAST = ["--n-translations", "6", "--n-rotations", "2"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Reference PNG, its depth as .npy and as a 16-bit PNG, a query 0.5 m away."""
    tmp = tmp_path_factory.mktemp("loc")
    spec = textured_room([REF])
    image, depth = render(spec, H, W)
    centre = np.array(REF) + np.array([0.3, -0.4, 0.05])
    rot = np.asarray(poses.rotation_from_ypr(-2.0))
    q_img, _ = L.render_at(spec, [centre], [rot], h=H, w=W)
    io.write_rgb(tmp / "ref.png", image)
    io.write_rgb(tmp / "query.png", q_img[0])
    io.write_rgb(tmp / "flat.png", np.full_like(image, 0.5))
    np.save(tmp / "depth.npy", depth)
    io.write_depth_png(tmp / "depth.png", depth)
    return tmp, centre - np.array(REF)


def _centre(text: str) -> np.ndarray:
    line = re.search(r"query centre in the reference frame \(m\):(.*)", text).group(1)
    return np.array([float(x) for x in line.split()])


@pytest.mark.parametrize("depth_file", ["depth.npy", "depth.png"])
def test_localize_prints_the_pose(files, depth_file, tmp_path, capsys):
    tmp, true_centre = files
    out = tmp_path / "pose.json"
    argv = ["localize", str(tmp / "query.png"), str(tmp / "ref.png"), str(tmp / depth_file)]
    assert cli.main([*argv, *FAST, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "localized: yes" in text and f"wrote {out}" in text
    # 8-bit images and 2 mm depth steps (PNG): still well inside 0.1 m.
    assert np.linalg.norm(_centre(text) - true_centre) < 0.1
    got = json.loads(out.read_text())
    R, t = np.array(got["R"]), np.array(got["t"])
    np.testing.assert_allclose(-R.T @ t, got["centre"], atol=1e-5)
    assert got["success"] and got["inliers"] >= 12 and got["size"] == [H, W]


def test_localize_reports_a_miss_with_status_1(files, capsys):
    tmp, _ = files
    argv = ["localize", str(tmp / "flat.png"), str(tmp / "ref.png"), str(tmp / "depth.npy")]
    assert cli.main([*argv, *FAST]) == 1
    assert "localized: no (query has 0 features)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "file not found"),
        ("bad solver", "invalid choice"),
        ("empty depth", "no valid depth"),
        ("tiny", "at least 16×32"),
    ],
)
def test_localize_user_errors_are_one_line_with_status_2(files, case, message, capsys):
    tmp, _ = files
    q, r, d = str(tmp / "query.png"), str(tmp / "ref.png"), str(tmp / "depth.npy")
    if case == "missing":
        argv = ["localize", str(tmp / "nope.png"), r, d]
    elif case == "bad solver":
        argv = ["localize", q, r, d, "--solver", "p3p"]
    elif case == "empty depth":
        np.save(tmp / "zeros.npy", np.zeros((H, W), np.float32))
        argv = ["localize", q, r, str(tmp / "zeros.npy")]
    else:
        argv = ["localize", q, r, d, "--height", "8"]
    # argparse's own usage errors are one line with status 2 too (cli._Parser, issue 18).
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and err.startswith("jpanocal localize: error:")
