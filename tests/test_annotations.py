"""The jaxtyping annotations agree with what the functions really accept and return."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_annotations_hold_at_runtime():
    script = Path(__file__).with_name("annotation_smoke.py")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "checked jpanocal.equirect" in out.stdout
