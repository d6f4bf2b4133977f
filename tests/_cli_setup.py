"""What the CLI tests share: the calibration flags of ``test_calibrate.CFG`` (so that one
pytest process compiles the step once), the common data flags, the test checkpoint."""

from __future__ import annotations

from pathlib import Path

import _standins

from jpanocal.models import checkpoint

H, W = 32, 64
ROOT = Path(__file__).resolve().parents[1]

# The flags of test_calibrate.CFG: in one pytest process the compiled step is shared.
CFG_FLAGS = [
    "--method",
    "ours",
    "--split",
    "0.5",
    "--n-aug",
    "2",
    "--lr",
    "1e-4",
    "--batch-size",
    "2",
]


def common(*ckpts: str) -> list[str]:
    """The common flags, ``--checkpoint`` with every one of ``ckpts``."""
    return [
        "--checkpoint",
        *ckpts,
        "--height",
        str(H),
        "--width",
        str(W),
        "--rooms",
        "1",
        "--cameras",
        "4",
    ]


def save_small_checkpoint(path: Path, *, transform=None) -> str:
    """The bundled model as an orbax checkpoint at ``path`` (``transform`` maps its
    variables first)."""
    model, variables = _standins.pretrained_model_and_variables()
    if transform is not None:
        variables = transform(variables)
    checkpoint.save_checkpoint(
        path, model=model, params=variables["params"], batch_stats=variables["batch_stats"]
    )
    return str(path)
