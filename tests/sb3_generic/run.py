"""
Run Stable-Baselines3's own generic tests, as SB3 ships them in the source distribution of the installed
version, with FastTD3 in TD3's place and FastSAC in SAC's (see ``sb3_generic_plugin.py``).

    python tests/sb3_generic/run.py                       # the modules of MODULES
    python tests/sb3_generic/run.py -- -k save_load -x    # pytest arguments after --
    python tests/sb3_generic/run.py --sb3-dir DIR         # an unpacked sdist already there (no download)

The sdist is fetched with pip (``pip download --no-deps --no-binary :all: stable-baselines3==<version>``) into
``--cache`` (default ``$SB3_SDIST_CACHE`` or ``~/.cache/sb3-fasttd3``), and its tests and ``pyproject.toml``
unpacked there once (not its sources, which would shadow the installed SB3). SB3's tests run from there with
SB3's own pytest configuration, unmodified.
"""

import argparse
import importlib.metadata
import os
import subprocess
import sys
import tarfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: SB3's test modules that parametrize over TD3 or SAC (the others do not involve them)
MODULES = (
    "test_save_load.py",
    "test_predict.py",
    "test_train_eval_mode.py",
    "test_run.py",
    "test_callbacks.py",
    "test_custom_policy.py",
    "test_deterministic.py",
    "test_dict_env.py",
    "test_identity.py",
    "test_n_step_replay.py",
    "test_spaces.py",
    "test_tensorboard.py",
    "test_vec_normalize.py",
    "test_gae.py",
    "test_sde.py",
    "test_cnn.py",
    "test_her.py",
)


def sb3_version() -> str:
    return importlib.metadata.version("stable_baselines3")


def fetch_sdist(cache: Path, version: str) -> Path:
    """:return: The unpacked source distribution of ``stable-baselines3==version`` (downloaded with pip once)."""
    root = cache / f"stable_baselines3-{version}"
    if (root / "tests").is_dir():
        return root
    cache.mkdir(parents=True, exist_ok=True)
    archive = cache / f"stable_baselines3-{version}.tar.gz"
    if not archive.exists():
        pip = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:"]
        subprocess.run([*pip, f"stable-baselines3=={version}", "-d", str(cache)], check=True)
    with tarfile.open(archive) as tar:
        # The tests and SB3's pytest configuration only: SB3's sources beside them would shadow the installed package
        members = [
            member
            for member in tar.getmembers()
            if member.name.startswith(f"{root.name}/tests/") or member.name == f"{root.name}/pyproject.toml"
        ]
        if hasattr(tarfile, "data_filter"):
            tar.extractall(cache, members, filter="data")
        else:  # pragma: no cover - Python < 3.10.12
            tar.extractall(cache, members)
    if not (root / "tests").is_dir():
        raise RuntimeError(f"{archive} has no tests/ folder: SB3's generic tests cannot be run from it")
    return root


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sb3-dir", type=Path, help="an unpacked SB3 source distribution (default: fetched with pip)")
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path(os.environ.get("SB3_SDIST_CACHE", Path.home() / ".cache" / "sb3-fasttd3")),
        help="where the sdist is downloaded and unpacked",
    )
    parser.add_argument("--modules", nargs="+", default=list(MODULES), help="SB3 test modules to run")
    parser.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    args = parser.parse_args(argv)

    root = args.sb3_dir.resolve() if args.sb3_dir else fetch_sdist(args.cache.expanduser(), sb3_version())
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HERE), env.get("PYTHONPATH")]))
    env.setdefault("OMP_NUM_THREADS", "1")
    command = [
        sys.executable,
        "-m",
        "pytest",
        "-c",
        str(root / "pyproject.toml"),
        "--rootdir",
        str(root),
        "-p",
        "sb3_generic_plugin",
        "-p",
        "no:cacheprovider",
        "-rfEs",
        *[str(Path("tests") / module) for module in args.modules],
        *args.pytest_args,
    ]
    print(" ".join(command), flush=True)
    return subprocess.run(command, cwd=root, env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
