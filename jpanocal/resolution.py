"""The model input size of a job: the checkpoint's native size unless asked otherwise.

A network predicts depth best at the size it was trained at: the bundled model lost
more than half its accuracy when run at twice its size, with no warning (issue 15).
So ``jpanocal calibrate``, ``evaluate`` and ``predict`` default ``--height/--width`` to
the checkpoint's **native size**, the ``"h"``/``"w"`` of its meta (which
:func:`jpanocal.models.save_pretrained` records and calibrated checkpoints inherit),
and warn in one line when another size is asked for. A checkpoint whose meta records
no size runs at :data:`DEFAULT_SIZE`, without a warning (there is nothing to compare
with). Sizes are 2:1 (equirectangular) and multiples of 32 (the UNet's five poolings).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

__all__ = [
    "DEFAULT_SIZE",
    "check_resolution",
    "gates_at",
    "job_size",
    "native_size",
    "levels_at",
    "recorded_size",
    "resolve_size",
    "trained_sizes",
]

log = logging.getLogger("jpanocal.resolution")

#: The model input size ``(h, w)`` for a checkpoint whose meta records no native size.
DEFAULT_SIZE = (128, 256)


def check_resolution(h: int, w: int) -> None:
    """One-line ``ValueError`` unless ``h`` and ``w`` are positive multiples of 32."""
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise ValueError(f"expected height and width divisible by 32, got {h}×{w}")


def recorded_size(meta: Mapping[str, Any] | None) -> tuple[int, int] | None:
    """The ``(h, w)`` a checkpoint's meta records, or None."""
    meta = meta or {}
    if meta.get("h") and meta.get("w"):
        return int(meta["h"]), int(meta["w"])
    return None


def native_size(meta: Mapping[str, Any] | None) -> tuple[int, int]:
    """The checkpoint's native input size ``(h, w)`` from its meta (``"h"``, ``"w"``),
    else :data:`DEFAULT_SIZE`."""
    return recorded_size(meta) or DEFAULT_SIZE


def resolve_size(
    meta: Mapping[str, Any] | None, *, h: int | None, w: int | None
) -> tuple[int, int]:
    """The input size to run at: ``--height/--width`` when given (one of them gives
    the other at 2:1), else the checkpoint's :func:`native_size`. Must be 2:1 and a
    multiple of 32."""
    if h is None and w is None:
        h, w = native_size(meta)
    elif w is None:
        w = 2 * h
    elif h is None:
        h = w // 2
    check_resolution(h, w)
    if w != 2 * h:
        raise ValueError(f"expected a 2:1 model input size (width = 2 × height), got {h}×{w}")
    return h, w


def job_size(
    meta: Mapping[str, Any] | None, *, h: int | None, w: int | None, doing: str = "running"
) -> tuple[int, int]:
    """:func:`resolve_size`, with one warning line when the size differs from the size
    the checkpoint records (``doing`` names the job: ``"calibrating"``, ...)."""
    h, w = resolve_size(meta, h=h, w=w)
    native = recorded_size(meta)
    own = [tuple(s) for s in (meta or {}).get("batch_stats_sizes", [])]
    if native is not None and (h, w) != native and (h, w) in own:
        # models.pretrained: statistics fitted at this size, so no warning.
        log.info(
            "%s at %d×%d with the checkpoint's BatchNorm statistics for that size (native %d×%d)",
            doing,
            h,
            w,
            *native,
        )
    elif native is not None and (h, w) != native:
        also = "".join(f" or {a}×{b}" for a, b in own)
        log.warning(
            "%s at %d×%d, but the checkpoint's native size is %d×%d%s (leave out "
            "--height/--width to run at it)",
            doing,
            h,
            w,
            *native,
            also,
        )
    return h, w


def trained_sizes(meta: Mapping[str, Any] | None) -> list[tuple[int, int]]:
    """The input sizes a checkpoint was fitted at: its native size and the sizes it holds
    BatchNorm statistics for (``meta["batch_stats_sizes"]``, ``models.pretrained``). Empty
    when the meta records no size."""
    native = recorded_size(meta)
    if native is None:
        return []
    own = [(int(h), int(w)) for h, w in (meta or {}).get("batch_stats_sizes", [])]
    return [native, *[s for s in own if s != native]]


def levels_at(meta: Mapping[str, Any] | None, h: int, w: int, *, doing: str = "running") -> bool:
    """Whether the levelling pre-pass (``jpanocal.upright``) runs at
    ``h``×``w``: at the sizes the checkpoint was fitted at (:func:`trained_sizes`), or
    when its meta records none. Elsewhere it is off, with one warning line.

    Why: the tilt is read from the network's predicted floor and ceiling, and outside
    the sizes it was fitted at that reading is noise. At 64×128 and 32×64 the bundled
    model (native 128×256) converged on tilts above 12° for up to 12 of 18 upright
    cameras a domain and levelled no tilted camera usefully; the half-turn test stops
    most of those readings, not all (BENCHMARKS.md, "Levelling noisy cameras")."""
    return _fitted_at(
        meta, h, w, doing, "the levelling of tilted cameras", "the tilt estimate is unreliable"
    )


def gates_at(meta: Mapping[str, Any] | None, h: int, w: int, *, doing: str = "running") -> bool:
    """Whether the noise-gate pre-pass (``calibrate.shallow_bn``) runs at ``h``×``w``: at the
    sizes the checkpoint was fitted at (:func:`trained_sizes`), or when its meta records
    none. Elsewhere it is off, with one warning line, as the levelling is.

    Why: at 64×128 the gate gained nothing significant in MAE on the noise domains (−2.2 %
    and −1.2 %) and made ``salt_pepper`` +4.1 % worse, its depth shrunk by 7 %
    (BENCHMARKS.md, "The noise gate at sizes the checkpoint was not fitted at"). Its
    verdicts there are right: the renderer's anti-aliased clean images read clean on their
    own at 64×128 and above, and the noisy ones noisy (``experiments/noise_by_size.py``;
    session 14 had read aliased renders, which do read noisier when smaller)."""
    return _fitted_at(meta, h, w, doing, "the noise gate", "it did not help")


def _fitted_at(meta, h: int, w: int, doing: str, what: str, why: str) -> bool:
    sizes = trained_sizes(meta)
    if not sizes or (int(h), int(w)) in sizes:
        return True
    log.warning(
        "%s at %d×%d: %s is off (%s outside the checkpoint's sizes %s)",
        doing,
        h,
        w,
        what,
        why,
        ", ".join(f"{a}×{b}" for a, b in sizes),
    )
    return False
