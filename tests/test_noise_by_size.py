"""experiments/noise_by_size.py: the noise gate's verdicts on renders of one size, and the
fact BENCHMARKS.md and ``resolution.gates_at`` rest on: at 64×128 the renderer's
anti-aliased clean images read clean on their own, and aliased ones (one ray a pixel, as
the tests render) read noisy."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import noise_by_size as X  # noqa: E402

from jpanocal import shifts  # noqa: E402
from jpanocal.calibrate import shallow_bn as B  # noqa: E402
from jpanocal.data import synthetic  # noqa: E402

THR = 0.0223  # the bundled model's: 3 × its source band (BENCHMARKS.md)


def _images(samples, domain="dataset"):
    pans = synthetic.make_panoramas(
        domain, n_rooms=2, cameras_per_room=3, h=64, w=128, seed=5, samples=samples
    )
    return np.stack([p.image for p in pans]).astype(np.float32)


def test_anti_aliased_renders_read_clean_at_64x128_and_aliased_ones_noisy():
    smooth, aliased = _images(4), _images(1)
    got = X.counts(smooth, THR, B.IMPULSE_THRESHOLD)
    # (median σ measured 0.014: a margin of a third below the threshold)
    assert got["images"] == 6 and got["read_noisy"] == 0 and got["sigma_median"] < 0.75 * THR
    sigma = np.asarray([B.noise_sigma(im) for im in aliased])
    got = X.counts(aliased, THR, B.IMPULSE_THRESHOLD)
    assert got["above_sigma"] == int((sigma > THR).sum()) >= 3
    assert got["read_noisy"] == int(B.image_verdicts(aliased, threshold=THR).sum())
    # The noise itself reads noisy on the smooth renders (both measures count).
    import jax

    key = jax.random.key(0)
    noisy = np.stack([np.asarray(shifts.apply_shift(key, im, "gaussian")) for im in smooth])
    assert X.counts(noisy, THR, B.IMPULSE_THRESHOLD)["read_noisy"] == 6
    sp = np.stack([np.asarray(shifts.apply_shift(key, im, "salt_pepper")) for im in smooth])
    got = X.counts(sp, THR, B.IMPULSE_THRESHOLD)
    assert got["above_impulse"] == got["read_noisy"] == 6
