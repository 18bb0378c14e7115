"""The declared dependencies match the imports: a fresh venv with only ``pip install .`` imports and runs the package."""

import subprocess
import venv
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_a_bare_install_imports_every_module_and_runs_the_helpers(tmp_path):
    venv.create(tmp_path / "venv", with_pip=True)
    python = str(tmp_path / "venv" / "bin" / "python")

    def run(*args: str) -> str:
        # A folder outside the repository, so that the installed package is imported, not the checkout
        result = subprocess.run([python, *args], cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
        return result.stdout

    run("-m", "pip", "install", "--quiet", "torch==2.13.0")
    run("-m", "pip", "install", "--quiet", str(REPOSITORY))
    assert "extras: none" in run(str(REPOSITORY / "tests" / "installed_check.py"))
    # A module that needs an extra fails without it, naming the missing package (the tests' venv, which has
    # every extra, imports it: tests/test_zoo.py)
    zoo_module = [python, "-c", "import sb3_fasttd3.zoo.hyperparams_opt"]
    result = subprocess.run(zoo_module, cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode != 0 and "No module named 'optuna'" in result.stderr
