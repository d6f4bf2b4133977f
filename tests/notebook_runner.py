"""Shared runner for the notebook tests: execute one notebook top to bottom with nbclient."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


def run_notebook(name: str, workdir: Path, *, env: dict[str, str] | None = None):
    """Execute ``notebooks/<name>`` with ``workdir`` as its working directory.

    The kernel imports this checkout's ``jpanocal`` (the repo root goes first on
    ``PYTHONPATH``) and runs on the CPU. The notebook must be saved without outputs.
    Returns ``(outputs, text)``: every code-cell output, and their printed text joined.
    """
    nb = nbformat.read(ROOT / "notebooks" / name, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        f"{name} was saved with outputs"
    )
    workdir.mkdir(parents=True, exist_ok=True)
    extra = {"JAX_PLATFORMS": "cpu", **(env or {})}
    extra["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    saved = {k: os.environ.get(k) for k in extra}
    os.environ.update(extra)
    try:
        NotebookClient(
            nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(workdir)}}
        ).execute()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs)
    return outputs, text


def images(outputs) -> list:
    """The PNG outputs among ``outputs``."""
    return [o for o in outputs if "image/png" in o.get("data", {})]
