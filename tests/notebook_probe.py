"""Run a notebook with one extra, read-only cell that saves the kernel's results.

The notebook tests compare what a notebook computes with the library call it
demonstrates, recomputed in the test. Some of those values live only in the
kernel (the calibrated predictions of notebook 04, the full-precision table of
notebook 05), so :func:`run_with_probe` appends one code cell *in memory* that writes
them to a JSON file: the notebook on disk is not changed, and its own cells run as
they are, through :func:`notebook_runner.run_notebook` (same kernel, same
``PYTHONPATH``).
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import nbformat

from notebook_runner import ROOT, run_notebook

# The probe's helpers, prefixed so as not to clash with the notebook's names.
_PROBE_HEAD = """
import json as _probe_json
import numpy as _probe_np

def _probe_plain(x):
    if isinstance(x, dict):
        return {str(k): _probe_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_probe_plain(v) for v in x]
    if hasattr(x, "tolist"):
        return _probe_np.asarray(x).tolist()
    return x
"""


def run_with_probe(name: str, workdir: Path, probe: str, *, env: dict[str, str] | None = None):
    """Execute ``notebooks/<name>`` plus ``probe``, a cell assigning a dict to ``PROBE``.

    ``PROBE`` (numbers, arrays, lists and dicts of them) is written as JSON in the
    kernel and returned as a third value after ``run_notebook``'s ``(outputs, text)``
    of the notebook's own cells.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    dump = workdir / "_probe.json"
    nb.cells.append(
        nbformat.v4.new_code_cell(
            _PROBE_HEAD
            + probe
            + f"\nopen({str(dump)!r}, 'w').write(_probe_json.dumps(_probe_plain(PROBE)))\n"
        )
    )
    copy = workdir.parent / f"{workdir.name}-probed-{name}"
    nbformat.write(nb, copy)
    # run_notebook reads ROOT / "notebooks" / name: an absolute name replaces that
    # prefix (pathlib), so the copy runs through the same runner. The probe cell prints
    # nothing, so the outputs and text are the notebook's own.
    outputs, text = run_notebook(str(copy.resolve()), workdir, env=env)
    return outputs, text, json.loads(dump.read_text())


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` in pixels from a PNG's IHDR chunk."""
    head = Path(path).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", path
    return struct.unpack(">II", head[16:24])


def floats_after(label: str, text: str) -> list[float]:
    """Every number printed right after ``label`` in ``text``."""
    return [float(x) for x in re.findall(re.escape(label) + r"\s*([-+0-9.eE]+)", text)]
