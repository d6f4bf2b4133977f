"""notebooks/03_synthetic_world.ipynb: one room per domain and the log-depth histogram."""

from __future__ import annotations

from notebook_runner import images, run_notebook


def test_notebook_03_runs(tmp_path):
    outputs, text = run_notebook(
        "03_synthetic_world.ipynb", tmp_path, env={"JPANOCAL_NB_OUT": str(tmp_path)}
    )
    assert (tmp_path / "synthetic_gallery.png").stat().st_size > 10_000
    assert (tmp_path / "mean_depth_hist.png").stat().st_size > 5_000
    assert len(images(outputs)) == 2
    for domain in ("source", "dataset", "large", "small", "rotation", "low_camera"):
        assert f"{domain:10s} mean ln D" in text
    assert text.count("100% inside") == 6
