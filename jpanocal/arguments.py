"""Checks of a job's arguments, run before any data is loaded or anything is compiled.

Each check raises ``ValueError`` with one line that names the ``jpanocal`` flag, the
expected range and the value received (``expected --lr finite and > 0, got nan``); the
CLI prints it and exits with status 2. The pipeline calls these first, so library
callers get the same checks.
"""

from __future__ import annotations

import math
import numbers
from pathlib import Path
from typing import Any

__all__ = [
    "check_calibrate",
    "check_count",
    "check_data",
    "check_fraction",
    "check_positive",
    "check_seed",
    "parse_prepasses",
]

#: Seeds go to ``jax.random.key`` and NumPy's generators, which take 0 ≤ seed < 2³².
SEED_RANGE = (0, 2**32)


def _is_int(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def check_count(flag: str, value: Any, *, minimum: int = 1) -> None:
    """An integer ≥ ``minimum``."""
    if not (_is_int(value) and value >= minimum):
        raise ValueError(f"expected {flag} an integer >= {minimum}, got {value!r}")


def check_positive(flag: str, value: Any) -> None:
    """A finite number > 0."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value > 0):
        raise ValueError(f"expected {flag} finite and > 0, got {value!r}")


def check_fraction(flag: str, value: Any) -> None:
    """A number in the open interval (0, 1)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not (ok and 0 < value < 1):
        raise ValueError(f"expected {flag} in (0, 1), got {value!r}")


def check_seed(flag: str, value: Any) -> None:
    lo, hi = SEED_RANGE
    if not (_is_int(value) and lo <= value < hi):
        raise ValueError(f"expected {flag} an integer in [0, 2**32), got {value!r}")


def check_data(data: Any) -> None:
    """A ``pipeline.DataConfig``: resolution (when given), where the panoramas come from
    (the domain, or the folder and its ``--format``), synthetic counts and seed."""
    h, w = data.h, data.w
    for flag, value in (("--height", h), ("--width", w)):
        if value is not None and not _is_int(value):
            raise ValueError(f"expected {flag} an integer, got {value!r}")
    if h is not None or w is not None:  # None: the checkpoint's native size, known later
        from jpanocal.resolution import resolve_size

        resolve_size(None, h=h, w=w)  # divisible by 32 and 2:1
    if data.data is None:
        from jpanocal.data import synthetic as syn

        if data.synthetic not in syn.DOMAINS:
            raise ValueError(
                f"unknown domain {data.synthetic!r}; expected one of {', '.join(syn.DOMAINS)}"
            )
    else:
        from jpanocal.data import LOADERS

        if not Path(data.data).exists():
            raise FileNotFoundError(f"no such dataset folder: {data.data}")
        if data.fmt not in LOADERS:
            raise ValueError(f"expected --format in {LOADERS}, got {data.fmt!r}")
    check_count("--rooms", data.rooms)
    check_count("--cameras", data.cameras)
    check_seed("--seed", data.seed)


def _check_prepass_flags(calib: Any) -> None:
    """The settings of the two pre-passes (``--noise-threshold``, ``--impulse-threshold``,
    ``--noise-per-batch``, ``--noise-blend``, ``--level-threshold``): each is read by its
    pre-pass only, so it is refused where ``--prepass`` leaves that pre-pass out."""
    from jpanocal.upright import UPRIGHT_THRESHOLD

    default = type(calib)()
    for flag, given in (
        ("--noise-threshold", calib.noise_threshold is not None),
        ("--impulse-threshold", calib.impulse_threshold is not None),
        ("--noise-per-batch", not calib.noise_per_image),
        ("--noise-blend", calib.noise_blend != default.noise_blend),
    ):
        if given and not calib.gates:
            raise ValueError(
                f"{flag} sets the noise gate, which does not run (add noise-gate to --prepass)"
            )
    t = calib.upright_threshold
    if not (isinstance(t, numbers.Real) and math.isfinite(t) and 0 <= t <= 180):
        raise ValueError(f"expected --level-threshold in [0, 180] degrees, got {t!r}")
    if t != UPRIGHT_THRESHOLD and not calib.levels:
        raise ValueError(
            "--level-threshold sets the levelling, which does not run (add level to --prepass)"
        )


def parse_prepasses(text: str) -> tuple[str, ...]:
    """``--prepass``'s value: ``none`` or comma-separated names (``noise-gate,level``)."""
    from jpanocal.calibrate import PREPASSES

    if text.strip() == "none":
        return ()
    names = [t.strip().replace("-", "_") for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in PREPASSES]
    if bad or not names:
        spelled = ", ".join(p.replace("_", "-") for p in PREPASSES)
        raise ValueError(f"expected --prepass 'none' or names from {spelled}, got {text!r}")
    return tuple(dict.fromkeys(names))


def check_calibrate(job: Any, calib: Any, data: Any, *, save_every: int = 1) -> None:
    """``pipeline.JobConfig``, ``calibrate.CalibConfig`` and ``pipeline.DataConfig`` of
    ``jpanocal calibrate``; ``save_every`` is ``--save-every``."""
    check_data(data)
    if job.mode not in ("online", "offline"):
        raise ValueError(f"expected --mode online or offline, got {job.mode!r}")
    if job.steps is not None:
        check_count("--steps", job.steps)
    check_seed("--seed", job.seed)
    if job.stretch_thresholds != "source":  # "source" needs the checkpoint: checked later
        from jpanocal.calibrate import resolve_stretch_thresholds

        resolve_stretch_thresholds(job.stretch_thresholds)
    if job.camera_height is not None:
        from jpanocal.calibrate import resolve, resolve_height_band

        resolve_height_band(camera_height=job.camera_height)
        trigger = resolve(calib).loss.stretch_trigger
        if trigger != "floor":
            raise ValueError(
                f"--camera-height is read by the floor trigger only; method {calib.method!r} "
                f"triggers the stretch loss with {trigger!r} (use --method ours-floor)"
            )
    from jpanocal.calibrate import resolve_impulse_threshold, resolve_noise_threshold

    if calib.noise_threshold is not None:
        resolve_noise_threshold(threshold=calib.noise_threshold)
    if calib.impulse_threshold is not None:
        resolve_impulse_threshold(threshold=calib.impulse_threshold)
    _check_prepass_flags(calib)
    o = calib.optim
    check_positive("--lr", o.learning_rate)
    wd = o.weight_decay
    if not (isinstance(wd, numbers.Real) and math.isfinite(wd) and wd >= 0):
        raise ValueError(f"expected weight decay finite and >= 0, got {wd!r}")
    check_count("--batch-size", o.batch_size)
    check_count("--epochs", o.epochs)
    check_count("--n-aug", calib.aug.n_aug, minimum=0)
    check_count("--hole-fill", calib.aug.hole_fill, minimum=0)
    check_fraction("--split", calib.split)
    check_count("--save-every", save_every)
