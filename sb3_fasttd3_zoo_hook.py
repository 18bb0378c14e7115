"""Registers FastTD3 with RL Zoo when ``rl_zoo3`` is imported, so that ``python -m rl_zoo3.train --algo fasttd3`` works.

Imported at interpreter start by ``sb3_fasttd3_zoo_hook.pth`` (installed into site-packages with
sb3-fasttd3). It only installs an import hook, which costs nothing until ``rl_zoo3`` is imported
(torch is not imported before that). Set ``SB3_FASTTD3_DISABLE_ZOO_HOOK=1`` to disable it.
"""

import importlib.machinery
import os
import sys

#: Set to 1 to leave RL Zoo untouched
DISABLE_VARIABLE = "SB3_FASTTD3_DISABLE_ZOO_HOOK"
#: The zoo modules whose tables FastTD3 is added to, right after each is loaded
WATCHED_MODULES = frozenset({"rl_zoo3.utils", "rl_zoo3.hyperparams_opt", "rl_zoo3.exp_manager"})


# (Plain classes: importing importlib.abc at every interpreter start would cost more than the hook)
class _RegisteringLoader:
    """Runs the original loader, then registers FastTD3 in what the module just defined."""

    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        from sb3_fasttd3.zoo import register

        register()

    def __getattr__(self, name):
        return getattr(self._loader, name)


class _ZooFinder:
    def find_spec(self, fullname, path=None, target=None):
        if fullname not in WATCHED_MODULES:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return None
        spec.loader = _RegisteringLoader(spec.loader)
        return spec


def install() -> None:
    """Install the import hook (once), unless disabled by ``SB3_FASTTD3_DISABLE_ZOO_HOOK``."""
    if os.environ.get(DISABLE_VARIABLE, "").strip().lower() in ("1", "true", "yes"):
        return
    if not any(isinstance(finder, _ZooFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _ZooFinder())


install()
