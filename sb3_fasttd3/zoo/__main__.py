"""``python -m sb3_fasttd3.zoo train|enjoy|record_video [rl_zoo3 arguments]``

The explicit route to RL Zoo: registers FastTD3, then runs the zoo's own script with the
remaining arguments. It does not depend on the import hook, so it also works in editable installs
and with ``SB3_FASTTD3_DISABLE_ZOO_HOOK=1``.
"""

import importlib
import runpy
import sys

COMMANDS = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy", "record_video": "rl_zoo3.record_video"}


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        print(__doc__)
        sys.exit(f"usage: python -m sb3_fasttd3.zoo {{{','.join(COMMANDS)}}} [rl_zoo3 arguments]")
    command = sys.argv.pop(1)
    # Load the zoo tables, then register FastTD3 in them before the script parses --algo
    for module in ("rl_zoo3.utils", "rl_zoo3.hyperparams_opt", "rl_zoo3.exp_manager"):
        importlib.import_module(module)
    from sb3_fasttd3.zoo import register

    register()
    sys.argv[0] = COMMANDS[command]
    runpy.run_module(COMMANDS[command], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
