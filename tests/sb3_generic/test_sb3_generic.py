"""SB3's own generic tests, from SB3's source distribution, with FastTD3 as TD3 and FastSAC as SAC (see run.py)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

RUN = Path(__file__).resolve().parent / "run.py"


@pytest.mark.slow
def test_sb3_generic_tests_pass_with_fasttd3_and_fastsac():
    """
    Every SB3 test that involves TD3 or SAC passes, but those ``sb3_generic_plugin.NOT_APPLICABLE`` lists with
    their reasons. Fetches the sdist with pip (PyPI) once, unless ``SB3_SDIST_DIR`` names an unpacked copy.
    """
    command = [sys.executable, str(RUN)]
    if os.environ.get("SB3_SDIST_DIR"):
        command += ["--sb3-dir", os.environ["SB3_SDIST_DIR"]]
    result = subprocess.run([*command, "--", "-q"], capture_output=True, text=True)
    assert result.returncode == 0, f"SB3's generic tests failed:\n{result.stdout[-20000:]}\n{result.stderr[-5000:]}"
