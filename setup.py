"""Everything else is declared in setup.cfg. This file maps the top-level ``hyperparams/`` folder (RL Zoo's layout)
to the package ``sb3_fasttd3.hyperparams`` and installs the RL Zoo hook's .pth file into site-packages."""

from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

HOOK_PTH = "sb3_fasttd3_zoo_hook.pth"


class BuildWithZooHook(build_py):
    """Put the .pth file at the root of the wheel (site-packages), next to sb3_fasttd3_zoo_hook.py."""

    def run(self) -> None:
        super().run()
        self.copy_file(str(Path(__file__).parent / HOOK_PTH), str(Path(self.build_lib) / HOOK_PTH))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib) / HOOK_PTH)]


setup(
    packages=[*find_packages(include=["sb3_fasttd3*"]), "sb3_fasttd3.hyperparams"],
    package_dir={"sb3_fasttd3.hyperparams": "hyperparams"},
    cmdclass={"build_py": BuildWithZooHook},
)
