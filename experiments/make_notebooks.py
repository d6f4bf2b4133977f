"""Write notebooks/04_calibrate_a_room.ipynb and 05_compare_methods.ipynb (without outputs).

python experiments/make_notebooks.py
"""

from __future__ import annotations

from pathlib import Path

import nbformat as nbf

ROOT = Path(__file__).resolve().parents[1]

NB04 = [
    (
        "md",
        """# 04 · Calibrating one room

A room of the synthetic **large-scene** domain (mean depth above 2.5 m) is out of
distribution for the bundled `synthetic-small` model, trained on medium rooms: its
depth comes out biased. We calibrate **offline** (paper Sec. 5.1) on a quarter of the
room's panoramas, augmented with A(I, D̂), and evaluate on the held-out rest.
At the model's native size (128×256) this takes a couple of minutes on a CPU.""",
    ),
    (
        "code",
        """import jax
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

from jpanocal import calibrate as C
from jpanocal import models
from jpanocal.data import synthetic

model, variables, meta = models.load_pretrained("synthetic-small")
# The model's native size (128×256). At half of it the network is outside the sizes it
# was trained at (source MAE 0.87 m against 0.20 m: BENCHMARKS.md, "Coverage at twice
# the native size"), so a smaller, faster run would show a broken model.
H, W = meta["h"], meta["w"]
room = synthetic.make_panoramas("large", n_rooms=1, cameras_per_room=8, h=H, w=W, seed=3)
print(len(room), "panoramas of room", room[0].room)""",
    ),
    (
        "md",
        "Calibrate with our loss (stretch + Chamfer + normal). The paper's learning rate 1e-4; two epochs over 2 panoramas × (1 + 3 augmented views).",
    ),
    (
        "code",
        """config = C.CalibConfig(
    method="ours", split=0.25, aug=C.AugConfig(n_aug=3),
    optim=C.OptimConfig(lr=1e-4, epochs=2),
)
result = C.calibrate_offline(model, variables, room, config, key=jax.random.key(0), progress=False)
held = [room[i] for i in result.eval_indices]
before, pred_before = C.evaluate(model, variables, held)
after, pred_after = C.evaluate(model, result.variables, held)
print(f"{result.steps} steps, {result.skipped} skipped")
for name, rows in (("before", before), ("after", after)):
    s = C.summarize(rows)
    print(f"{name:7s} MAE {s['mae']:.3f} m  AbsRel {s['abs_rel']:.3f}  RMSE {s['rmse']:.3f}  δ1 {s['delta1']:.3f}")""",
    ),
    ("md", "Depth before and after, and the absolute error maps against ground truth."),
    (
        "code",
        """fig, axes = plt.subplots(2, 3, figsize=(12, 4.2))
p, gt = held[0], held[0].depth
vmax = float(np.percentile(gt, 99))
err_max = float(np.percentile(np.abs(pred_before[0] - gt), 99))
panels = [("RGB", p.image, None), ("ground truth", gt, "turbo"), ("depth before", pred_before[0], "turbo"),
          ("depth after", pred_after[0], "turbo"), ("|error| before", np.abs(pred_before[0] - gt), "magma"),
          ("|error| after", np.abs(pred_after[0] - gt), "magma")]
for ax, (title, img, cmap) in zip(axes.flat, panels):
    kw = {} if cmap is None else {"cmap": cmap, "vmin": 0, "vmax": err_max if "error" in title else vmax}
    ax.imshow(img, **kw); ax.set_title(title); ax.axis("off")
fig.tight_layout()
fig.savefig("calibrate_a_room.png", dpi=90)
print("saved calibrate_a_room.png")""",
    ),
]

NB05 = [
    (
        "md",
        """# 05 · Comparing methods (a small Figure 6)

Online adaptation, the original's protocol: a stream of panoramas arrives in batches
of 4; each batch is predicted and scored, then one step is taken. Two target
domains, our method against a test-time baseline, at the model's native size (128×256).
The full figure, with per-room statistics, is
`experiments/paper_tables.py --table baselines --mode online`.""",
    ),
    (
        "code",
        """import jax
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

from jpanocal import calibrate as C
from jpanocal import models
from jpanocal.data import synthetic

model, variables, meta = models.load_pretrained("synthetic-small")
H, W = meta["h"], meta["w"]  # the native size (notebook 04 says why)
DOMAINS = ["large", "small"]
METHODS = ["ours", "flip"]""",
    ),
    (
        "code",
        """mae = {}
for d in DOMAINS:
    stream = synthetic.make_panoramas(d, n_rooms=1, cameras_per_room=8, h=H, w=W, seed=1)
    before, _ = C.evaluate(model, variables, stream)
    mae[d] = {"no adaptation": C.summarize(before)["mae"]}
    for m in METHODS:
        cfg = C.CalibConfig(method=m, optim=C.OptimConfig(lr=1e-4))
        res = C.calibrate_online(model, variables, stream, cfg, key=jax.random.key(0), progress=False)
        mae[d][m] = C.summarize(res.online)["mae"]
    print(d, {k: round(v, 3) for k, v in mae[d].items()})""",
    ),
    (
        "code",
        """labels = ["no adaptation", *METHODS]
x = np.arange(len(DOMAINS))
fig, ax = plt.subplots(figsize=(7, 3.2))
for j, m in enumerate(labels):
    ax.bar(x + (j - (len(labels) - 1) / 2) * 0.25, [mae[d][m] for d in DOMAINS], 0.25, label=m)
ax.set_xticks(x, DOMAINS); ax.set_ylabel("online MAE [m]"); ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig("compare_methods.png", dpi=90)
print("saved compare_methods.png")""",
    ),
]


def build(cells, path: Path) -> None:
    nb = nbf.v4.new_notebook()
    nb.cells = [
        nbf.v4.new_markdown_cell(t) if k == "md" else nbf.v4.new_code_cell(t) for k, t in cells
    ]
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nbf.write(nb, path)


if __name__ == "__main__":
    build(NB04, ROOT / "notebooks" / "04_calibrate_a_room.ipynb")
    build(NB05, ROOT / "notebooks" / "05_compare_methods.ipynb")
    print("wrote notebooks 04 and 05")
