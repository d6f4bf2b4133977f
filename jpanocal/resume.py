"""What ``calibrate --resume`` needs beside the saved states (``calibrate.checkpoints``).

An interrupted run leaves, in its output's work folder (``outputs.OutputFolder``),
``resume/states/`` (the latest saved state, per room in offline mode) and
``resume/run.json``: the run's configs and whether it may replace earlier outputs. The
next run on the same output continues it (``--resume``, with the same configs: any
difference is refused, naming it), discards it (``--overwrite``) or is refused, so a
saved state is never dropped silently.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

from jpanocal.outputs import OutputFolder

__all__ = ["RECORD", "prepare", "run_record", "saved_steps", "write_record"]

RECORD = "run.json"


def saved_steps(rdir: Path) -> list[int]:
    """The steps saved under ``rdir/states`` (per room in offline mode), sorted."""
    return sorted(int(p.name[5:]) for p in rdir.glob("states/**/step_*") if p.name[5:].isdigit())


def run_record(*, job: Any, calib: Any, data: Any) -> dict:
    """What must match for ``--resume`` to continue a run: the ``JobConfig`` (but
    ``steps``), the ``CalibConfig`` and the ``DataConfig``, as JSON."""
    record = {
        "job": {k: v for k, v in dataclasses.asdict(job).items() if k != "steps"},
        "calib": dataclasses.asdict(calib),
        "data": dataclasses.asdict(data),
    }
    return json.loads(json.dumps(record, default=str))


def _flat(tree, prefix: str = "") -> dict:
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for k, v in tree.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else k))
    return out


def write_record(folder: OutputFolder, record: dict, *, overwrite: bool) -> None:
    """Store ``record`` (and whether the run may replace earlier outputs) for a resume."""
    path = folder.resume_dir / RECORD
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"record": record, "overwrite": overwrite}, indent=1))
    tmp.replace(path)  # atomic: a killed run leaves the old record or the new one


def prepare(
    folder: OutputFolder, record: dict, *, resume: bool, overwrite: bool
) -> tuple[bool, bool]:
    """``(resuming, overwrite)`` for this run, given what an interrupted run left in
    ``folder.resume_dir``. A state left there is continued (``resume``), discarded
    (``overwrite``) or else refused, never silently lost."""
    rdir = folder.resume_dir
    states = saved_steps(rdir)
    if not states:  # nothing saved yet (or nothing there): a new run
        shutil.rmtree(rdir, ignore_errors=True)
        return False, overwrite
    try:
        saved = json.loads((rdir / RECORD).read_text())
    except (OSError, ValueError):
        saved = None
    if resume and saved is None:
        raise ValueError(
            f"cannot resume the interrupted run on {folder.out}: its record {rdir / RECORD} is "
            "missing or unreadable; pass --overwrite to start again"
        )
    if resume:
        then, now = _flat(saved["record"]), _flat(record)
        diff = sorted(k for k in then.keys() | now.keys() if then.get(k) != now.get(k))
        if diff:
            shown = "; ".join(f"{k}: {then.get(k)!r} then, {now.get(k)!r} now" for k in diff[:4])
            raise ValueError(
                f"--resume: the interrupted run on {folder.out} had other settings ({shown}); "
                "rerun with its settings, or pass --overwrite instead to start again"
            )
        return True, overwrite or bool(saved.get("overwrite"))
    if overwrite:
        shutil.rmtree(rdir)
        return False, overwrite
    raise ValueError(
        f"{folder.out} has the saved state of an interrupted run (up to step {states[-1]}, in "
        f"{rdir}); pass --resume to continue it, or --overwrite to discard it"
    )
