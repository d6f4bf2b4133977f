"""OpenMP wait policy for the runtimes that jpanocal's optional back ends load.

pykdtree (its own vendored libgomp) and oneDNN (the system libgomp) each start an OpenMP
team. libgomp reads ``OMP_WAIT_POLICY`` once, when it loads. With the default (active)
policy the team's workers spin after each parallel region, on the cores that XLA's own
threads need next: measured on the 2-core Xeon, the losses' value_and_grad took 0.46 s
that way and 0.37 s with PASSIVE (pykdtree, BENCHMARKS.md), and the pano3d B=4 Adam step
with ``conv="onednn"`` 5.76 s and 5.40 s (one ad-hoc comparison, docs/decisions.md).
:func:`passive_wait` sets PASSIVE around one import or
library load, unless the user chose a policy; OpenMP runtimes loaded later (torch's) do
not see it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


@contextlib.contextmanager
def passive_wait() -> Iterator[None]:
    """``OMP_WAIT_POLICY=PASSIVE`` inside the block, if the variable is unset."""
    unset = "OMP_WAIT_POLICY" not in os.environ
    if unset:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    try:
        yield
    finally:
        if unset:
            del os.environ["OMP_WAIT_POLICY"]
