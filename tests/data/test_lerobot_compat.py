"""The real ``lerobot`` (0.6.x) loads what our writer writes (slow: needs or creates a separate venv)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "check_lerobot_compat.py"


@pytest.mark.slow
def test_lerobot_loads_our_datasets():
    # creates /work/lerobot_venv (or $COLLABVLA_LEROBOT_VENV) when missing: several GB, minutes
    result = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=3600)
    lines = result.stdout.strip().splitlines()
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert lines[-1].endswith(" 0 failed") and not any(line.startswith("FAIL") for line in lines)
