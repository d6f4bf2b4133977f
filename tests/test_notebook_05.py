"""notebooks/05_compare_methods.ipynb: its per-method table is the library's online MAE."""

from __future__ import annotations

import ast
import re

import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import models
from jpanocal.data import synthetic
from notebook_probe import png_size, run_with_probe

# After the loop, ``stream``, ``before`` and ``res`` are those of the last domain and
# method ("small", "flip"); ``mae`` holds the whole table at full precision.
PROBE = """
PROBE = {"mae": mae, "online": res.online, "before": before, "steps": res.steps,
         "skipped": res.skipped}
"""


@pytest.mark.slow
def test_notebook_05_table_is_the_online_mae(tmp_path):
    work = tmp_path / "notebooks"
    _, text, got = run_with_probe("05_compare_methods.ipynb", work, PROBE)
    table = got["mae"]
    # The printed table is the kernel's, rounded to 3 decimals.
    printed = {m[0]: ast.literal_eval(m[1]) for m in re.findall(r"^(\w+) (\{.*\})$", text, re.M)}
    assert set(printed) == {"large", "small"}, text
    for d, row in printed.items():
        assert set(row) == {"no adaptation", "ours", "flip"}
        assert row == {k: round(v, 3) for k, v in table[d].items()}, d

    # "no adaptation" is the bundled model's MAE on the domain's stream, recomputed here
    # (the same program on the same CPU: float32 rounding).
    model, variables, _ = models.load_pretrained("synthetic-small")
    for d in ("large", "small"):
        stream = synthetic.make_panoramas(d, n_rooms=1, cameras_per_room=8, h=128, w=256, seed=1)
        rows, _ = C.evaluate(model, variables, stream)
        assert table[d]["no adaptation"] == pytest.approx(C.summarize(rows)["mae"], rel=1e-6)

    # The online protocol, on the run the kernel kept ("small", "flip"): 8 panoramas in
    # batches of 4 are 2 steps; each batch is scored *before* its step, so the first
    # batch's online metrics are the unadapted network's, the second's are not.
    assert got["steps"] == 2 and got["skipped"] == 0
    online, before = got["online"], got["before"]
    assert table["small"]["flip"] == pytest.approx(np.mean([r["mae"] for r in online]), rel=1e-6)
    # Batch of 4 through the online predictor vs the sharded evaluator: two XLA programs,
    # equal up to float32 summation order (measured ≤ 1e-7 relative; 1e-5 allows for it).
    for r, b in zip(online[:4], before[:4], strict=True):
        assert r["mae"] == pytest.approx(b["mae"], rel=1e-5)
    assert all(abs(r["mae"] - b["mae"]) > 1e-6 for r, b in zip(online[4:], before[4:], strict=True))
    assert "saved compare_methods.png" in text
    assert png_size(work / "compare_methods.png") == (7 * 90, int(3.2 * 90))  # figsize × dpi
