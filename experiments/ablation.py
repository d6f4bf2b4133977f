"""Table 1: ours and its five ablations, offline on the 10% split, MAE/AbsRel/RMSE/SqRel.

The ablations remove one part of ours (the paper's method) each: a loss term or the
augmented views.

Averaged over the target domains (per-domain numbers in the JSON/CSV).

    PYTHONPATH=. python experiments/ablation.py [--quick] [--data PATH --format F]
"""

from __future__ import annotations

import sys

import _common as E
import numpy as np
from offline_adaptation import run

METHODS = [
    "ours",
    "ours-no-stretch",
    "ours-no-chamfer",
    "ours-no-normal",
    "ours-no-aug",
]
COLS = ["mae", "abs_rel", "rmse", "sq_rel"]


def main(argv=None) -> int:
    args = E.parser("ablation", __doc__.splitlines()[0]).parse_args(argv)
    methods = args.methods or (METHODS[:2] if args.quick else METHODS)
    _, full = run(args, methods, {0.1: 1 if args.quick else 10}, "ablation", "Ablation (Table 1)")
    mean = {
        m: {c: float(np.mean([full[d][m][c] for d in full])) for c in COLS}
        for m in ["no adaptation", *methods]
    }
    base = mean["no adaptation"]["mae"]
    for m in mean:
        mean[m]["mae_reduction"] = 1 - mean[m]["mae"] / base
    (args.out / "ablation_mean.md").write_text(E.markdown(mean, [*COLS, "mae_reduction"], "{:.4f}"))
    print(E.markdown(mean, [*COLS, "mae_reduction"], "{:.4f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
