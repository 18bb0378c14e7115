"""Checkpoints that are never left half-written, and the checks a file passes before it is loaded."""

import contextlib
import json
import os
import pathlib
import random
import tempfile
import zipfile
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.save_util import json_to_data

from sb3_fasttd3.version import __version__

#: Version of the layout of saved models; a checkpoint with another one is refused at load time.
#: 2 (0.1.0): per-key observation normalisers, features extractors, the algorithm's name, RNG and rollout state
#: 3 (0.2.0): FastSAC's actor as one network whose outputs are the mean and the log std (``net.*`` for
#: ``latent_pi.*``, ``mu``, ``log_std``); the policies' ``network`` and ``simnorm`` arguments
CHECKPOINT_FORMAT = 3
#: The first bytes of every zip file
ZIP_SIGNATURE = b"PK\x03\x04"


class CheckpointError(ValueError):
    """A file that cannot be loaded as the checkpoint asked for; the message says what it is and what to do."""


def capture_rng_states(device: th.device) -> dict[str, Any]:
    """:return: The states of the random generators training draws from: Python's, numpy's, torch's (and CUDA's)."""
    states = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": th.get_rng_state()}
    if device.type == "cuda":
        states["cuda"] = th.cuda.get_rng_state(device)
    return states


def restore_rng_states(states: dict[str, Any]) -> None:
    """Put the random generators back into the states of :func:`capture_rng_states` (CUDA's when a GPU is there)."""
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    th.set_rng_state(states["torch"])
    if "cuda" in states and th.cuda.is_available():
        th.cuda.set_rng_state(states["cuda"])


def final_path(path: str | pathlib.Path, suffix: str) -> pathlib.Path:
    """:return: The file SB3 writes for ``path``: with ``.suffix`` added when ``path`` has none."""
    path = pathlib.Path(path)
    return path if path.suffix else pathlib.Path(f"{path}.{suffix}")


@contextlib.contextmanager
def atomic_file(path: str | pathlib.Path, suffix: str) -> Iterator[pathlib.Path]:
    """
    Write a file so that it is either complete or not there: the block writes to a temporary file
    in the same folder, which is flushed to disk and renamed onto the final path only when the block
    ends normally. A crash or a Ctrl-C before then leaves the previous file, if any, untouched.

    :param path: The file to write (``.suffix`` is added when it has none, as SB3 does)
    :param suffix: The file's suffix (``"zip"``, ``"pkl"``)
    :return: The temporary path to write to
    """
    final = final_path(path, suffix)
    final.parent.mkdir(parents=True, exist_ok=True)
    descriptor, name = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.", suffix=f".{suffix}")
    os.close(descriptor)
    temporary = pathlib.Path(name)
    try:
        yield temporary
        with open(temporary, "rb+") as file:
            os.fsync(file.fileno())
        os.replace(temporary, final)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def read_checkpoint_data(path: str | pathlib.Path | Any) -> dict[str, Any]:
    """
    :param path: A checkpoint saved by ``model.save`` (a path, SB3's ``.zip`` suffix optional, or an open file)
    :return: Its ``data`` entry, still JSON (deserialised only where this module needs it)
    :raises CheckpointError: For a file that is not a zip file, a truncated one, or a zip without SB3's data
    """
    with contextlib.ExitStack() as stack:
        if isinstance(path, (str, pathlib.Path)):
            path = pathlib.Path(path)
            if not path.exists() and final_path(path, "zip").exists():
                path = final_path(path, "zip")
            # A missing file raises FileNotFoundError, as SB3's load does
            file = stack.enter_context(open(path, "rb"))
        else:
            file = path
            start = file.tell()
            stack.callback(file.seek, start)
        return _checkpoint_data(file, path)


def _checkpoint_data(file: Any, name: Any) -> dict[str, Any]:
    start = file.tell()
    # A zip's first local header: its signature, and 26 bytes on, the length of the first entry's name
    header = file.read(30)
    first_entry = file.read(int.from_bytes(header[26:28], "little")) if len(header) == 30 else b""
    signature = header[:4]
    file.seek(start)
    try:
        with zipfile.ZipFile(file) as archive:
            if "data" not in archive.namelist():
                if signature == ZIP_SIGNATURE and first_entry == b"data":
                    # model.save() writes "data" first: what was found is a zip stored inside a truncated one
                    raise zipfile.BadZipFile("its central directory is missing")
                raise CheckpointError(
                    f"{name} is a zip file but not a checkpoint saved by model.save() (it has no 'data' entry)"
                )
            return json.loads(archive.read("data"))
    except (zipfile.BadZipFile, EOFError, OSError) as error:
        if signature == ZIP_SIGNATURE:
            raise CheckpointError(
                f"{name} is a truncated or damaged checkpoint (a zip file whose end is missing or unreadable: "
                f"{error}): a copy or a save that did not finish. Load an earlier checkpoint."
            ) from error
        raise CheckpointError(f"{name} is not a checkpoint: not a zip file (it starts with {signature!r})") from error


def check_checkpoint(
    path: str | pathlib.Path | Any,
    algorithm: str,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> None:
    """
    Refuse, before anything is loaded, a file that is not a checkpoint of ``algorithm`` in this
    package's format, or one for other observation or action spaces than the env it is loaded with.

    :param path: The checkpoint
    :param algorithm: The class name of the algorithm loading it
    :param observation_space: The observation space of the env it is loaded with (None: no env)
    :param action_space: The action space of the env it is loaded with
    :raises CheckpointError: Saying which of these it is and what to do
    """
    data = read_checkpoint_data(path)
    saved_format = data.get("_fasttd3_checkpoint_format")
    saved_version = data.get("_fasttd3_version", "unknown")
    if saved_format is None:
        raise CheckpointError(f"{path} is not a {algorithm} checkpoint (no sb3-fasttd3 checkpoint format in its data)")
    if saved_format != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} was saved by sb3-fasttd3 {saved_version} (checkpoint format {saved_format}); "
            f"this sb3-fasttd3 {__version__} reads format {CHECKPOINT_FORMAT}. "
            f"Load it with sb3-fasttd3=={saved_version}."
        )
    saved_algorithm = data.get("_fasttd3_algorithm")
    if saved_algorithm != algorithm:
        raise CheckpointError(f"{path} is a {saved_algorithm} checkpoint: load it with {saved_algorithm}.load")
    for what, space in (("observation", observation_space), ("action", action_space)):
        key = f"{what}_space"
        if space is not None and key in data:
            saved = json_to_data(json.dumps({key: data[key]}))[key]
            if saved != space:
                raise CheckpointError(
                    f"{path} was trained with the {what} space {saved}, but the env it is loaded with has {space}: "
                    f"pass an env with the checkpoint's spaces, or load it without an env to use it for prediction"
                )
