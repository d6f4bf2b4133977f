"""Table B.3: each test-time loss alone, offline 10% (N_aug = 10), on a 'dataset shift'
room and a 'large scene' room.

    PYTHONPATH=. python experiments/loss_comparison.py [--quick] [--data PATH --format F]
"""

from __future__ import annotations

import sys

import _common as E
from offline_adaptation import run

METHODS = [
    "flip",
    "mask",
    "photometric",
    "pseudo-label",
    "normal-only",
    "stretch-only",
    "chamfer-only",
]


def main(argv=None) -> int:
    args = E.parser("loss_comparison", __doc__.splitlines()[0]).parse_args(argv)
    if args.domains is None and args.data is None:
        args.domains = ["dataset", "large"]
    args.rooms = 1  # one room per case, as the supplement
    methods = args.methods or (METHODS[:2] if args.quick else METHODS)
    run(
        args,
        methods,
        {0.1: 1 if args.quick else 10},
        "loss_comparison",
        "Loss comparison (Table B.3)",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
