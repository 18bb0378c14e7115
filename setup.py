"""Everything is declared in setup.cfg; this file only installs the RL Zoo hook's .pth file into site-packages."""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HOOK_PTH = "sb3_fasttd3_zoo_hook.pth"


class BuildWithZooHook(build_py):
    """Put the .pth file at the root of the wheel (site-packages), next to sb3_fasttd3_zoo_hook.py."""

    def run(self) -> None:
        super().run()
        self.copy_file(str(Path(__file__).parent / HOOK_PTH), str(Path(self.build_lib) / HOOK_PTH))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib) / HOOK_PTH)]


setup(cmdclass={"build_py": BuildWithZooHook})
