"""
Checkpoints that are never left half-written, the checks a file passes before it is loaded, and what an
exact resume saves and restores besides SB3's attributes (random generators, envs' snapshot).
"""

import contextlib
import errno
import io
import json
import os
import pathlib
import pickle
import random
import re
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.save_util import json_to_data
from stable_baselines3.common.type_aliases import GymEnv

from sb3_fasttd3.common.acceleration import CompiledFunction
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, observation_shapes
from sb3_fasttd3.common.distributional import make_support
from sb3_fasttd3.common.env_state import restore_vec_env, snapshot_vec_env
from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.validation import ArgumentChecker, check_support
from sb3_fasttd3.common.vec_env import to_numpy
from sb3_fasttd3.version import __version__

#: Version of the layout of saved models; a checkpoint with another one is refused at load time.
#: 2 (0.1.0): per-key observation normalisers, features extractors, the algorithm's name, RNG and rollout state
#: 3 (0.2.0): FastSAC's actor as one network whose outputs are the mean and the log std (``net.*`` for
#: ``latent_pi.*``, ``mu``, ``log_std``); the policies' ``network`` and ``simnorm`` arguments
#: 4 (0.2.0, later): a LayerNorm before the MLPs' SimNorm (``simnorm_layer_norm``); a format-3 checkpoint loads with its
#: layout (``simnorm_layer_norm=False``)
CHECKPOINT_FORMAT = 4
#: The formats this version loads
READABLE_FORMATS = (3, 4)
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
    ends normally. A crash or a Ctrl-C before then leaves the previous file, if any, untouched; the
    temporary file of a process killed during a save is removed by the next save into the folder.

    :param path: The file to write (``.suffix`` is added when it has none, as SB3 does)
    :param suffix: The file's suffix (``"zip"``, ``"pkl"``)
    :return: The temporary path to write to
    :raises OSError: For a full disk, saying that the previous file is intact
    """
    final = final_path(path, suffix)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_abandoned_temporaries(final.parent)
    # The writer's process id in the name tells a save in progress from one abandoned by a killed process
    descriptor, name = tempfile.mkstemp(
        dir=final.parent, prefix=f".{final.name}.{TEMPORARY_MARK}{os.getpid()}.", suffix=f".{suffix}"
    )
    os.close(descriptor)
    temporary = pathlib.Path(name)
    try:
        yield temporary
        with open(temporary, "rb+") as file:
            os.fsync(file.fileno())
        os.replace(temporary, final)
    except BaseException as error:
        temporary.unlink(missing_ok=True)
        if isinstance(error, OSError) and error.errno == errno.ENOSPC:
            previous = f"the previous {final.name} is intact" if final.exists() else f"no {final.name} was written"
            raise OSError(
                errno.ENOSPC, f"No space left on the device to save {final} ({previous}): free space and save again"
            ) from error
        raise


#: The temporary files of :func:`atomic_file`: ``.<final name>.sb3-fasttd3-tmp-<writer's pid>.<random>.<suffix>``
TEMPORARY_MARK = "sb3-fasttd3-tmp-"
TEMPORARY_NAME = re.compile(rf"^\..+\.{TEMPORARY_MARK}(?P<pid>\d+)\.[^.]+\.(zip|pkl|pt)$")


def remove_abandoned_temporaries(folder: pathlib.Path) -> list[pathlib.Path]:
    """
    Remove the temporary files that saves into ``folder`` left behind when their process was killed (SIGKILL, an
    out-of-memory kill, a power cut: nothing ran to remove them). A temporary file of a live process is a save in
    progress and is left alone.

    :return: The files removed
    """
    removed = []
    for path in folder.glob(".*"):
        match = TEMPORARY_NAME.match(path.name)
        if match is None or process_alive(int(match["pid"])):
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def process_alive(pid: int) -> bool:
    """:return: Whether a process with this id runs (one of another user counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    if saved_format not in READABLE_FORMATS:
        readable = " and ".join(str(number) for number in READABLE_FORMATS)
        raise CheckpointError(
            f"{path} was saved by sb3-fasttd3 {saved_version} (checkpoint format {saved_format}); "
            f"this sb3-fasttd3 {__version__} reads formats {readable}. "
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


def write_atomically(path: str | pathlib.Path | Any, suffix: str, write: Callable[[Any], None]) -> str | None:
    """
    :param path: Where to write: a path (written through :func:`atomic_file`) or an open file (written as it is)
    :param suffix: The file's suffix, added to a path that has none (``"zip"``, ``"pkl"``)
    :param write: Writes the file, given the path or open file to write to (SB3's ``save``, ``save_replay_buffer``)
    :return: The path of the file written, or None for an open file
    """
    if not isinstance(path, (str, pathlib.Path)):
        write(path)
        return None
    with atomic_file(path, suffix) as temporary:
        write(temporary)
    return str(final_path(path, suffix))


@contextlib.contextmanager
def resume_state_attached(model: Any) -> Iterator[None]:
    """
    Within the block, ``model`` carries what its file records besides SB3's attributes: this package's checkpoint
    format, version and algorithm, and what an exact resume needs (the random generators' states, the envs'
    snapshot where they have one), as attributes that ``model.save`` writes; device observations of tensor-step
    envs are moved to the host, as SB3 keeps numpy observations.
    """
    model._fasttd3_checkpoint_format = CHECKPOINT_FORMAT
    model._fasttd3_version = __version__
    model._fasttd3_algorithm = type(model).__name__
    model._rng_states = capture_rng_states(model.device)
    model._env_snapshot = snapshot_vec_env(model.env)
    if model._last_obs is not None:
        model._last_obs = to_numpy(to_device(model._last_obs, model.device))
    try:
        yield
    finally:
        model._rng_states = model._env_snapshot = None


def restore_resume_state(model: Any, force_reset: bool) -> None:
    """
    Put a model just loaded back where it was saved: the random generators' states, and with ``force_reset=False``
    the envs' state from their snapshot (or, where there is none or it does not fit, a warning that the envs start
    new episodes at the next ``learn()``). A rank other than 0 of a distributed run takes its own state from the file
    it saved beside the model (:func:`restore_rank_state` has put it on the model).
    """
    if model._rng_states is not None:
        restore_rng_states(model._rng_states)
    if model.env is not None and not force_reset:
        problem = "it was saved without one" if model._env_snapshot is None else None
        problem = problem or restore_vec_env(model.env, model._env_snapshot)
        if problem is not None:
            # The saved last observation does not match the envs' state: they start new episodes instead
            model._last_obs = None
            warnings.warn(
                f"The envs' state could not be restored ({problem}): they are reset at the next learn() "
                "(new episodes; the learning state is restored exactly)"
            )
    model._rng_states = model._env_snapshot = None


@contextlib.contextmanager
def replay_buffer_file(path: Any) -> Iterator[None]:
    """Within the block, an error of unpickling ``path`` is raised as a :class:`CheckpointError` saying what it is."""
    try:
        yield
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, IndexError) as error:
        raise CheckpointError(
            f"{path} is not a replay buffer saved by save_replay_buffer(), or it is truncated or damaged "
            f"({type(error).__name__}: {error})"
        ) from error


def check_replay_buffer(buffer: Any, path: Any, n_envs: int, observation_space: spaces.Space, action_dim: int) -> None:
    """
    :raises CheckpointError: If the buffer loaded from ``path`` is not a ``DeviceReplayBuffer`` of ``n_envs`` envs
        with observations of ``observation_space``'s shapes and actions of ``action_dim`` components
    """
    if not isinstance(buffer, DeviceReplayBuffer):
        raise CheckpointError(f"{path} holds a {type(buffer).__name__}, not a DeviceReplayBuffer saved by this package")
    if (
        buffer.n_envs != n_envs
        or buffer.obs_shapes != observation_shapes(observation_space)
        or buffer.action_dim != action_dim
    ):
        raise CheckpointError(
            f"The replay buffer was saved for {buffer.n_envs} envs with observations {buffer.obs_shapes} and "
            f"{buffer.action_dim}-dimensional actions, but this model has {n_envs} envs with "
            f"{observation_shapes(observation_space)} and {action_dim}-dimensional actions"
        )


def earlier_layout(path: Any) -> dict[str, Any]:
    """
    :return: The saved attributes that build a checkpoint of an earlier format with its own layout, as SB3's
        ``custom_objects``: format 3's policies had SimNorm straight after the Linear (``simnorm_layer_norm=False``)
    """
    data = read_checkpoint_data(path)
    if data.get("_fasttd3_checkpoint_format") != 3 or "policy_kwargs" not in data:
        return {}
    policy_kwargs = json_to_data(json.dumps({"policy_kwargs": data["policy_kwargs"]}))["policy_kwargs"]
    return {"policy_kwargs": {**policy_kwargs, "simnorm_layer_norm": False}}


def rank_file(path: str | pathlib.Path, suffix: str, rank: int, rank_suffix: str) -> pathlib.Path:
    """:return: The file beside ``path`` (a model's ``.zip``, a buffer's ``.pkl``) holding rank ``rank``'s own state."""
    final = final_path(path, suffix)
    return final.with_name(f"{final.stem}.rank{rank}.{rank_suffix}")


def restore_rank_state(model: Any, path: Any) -> bool:
    """
    On a rank other than 0 of a distributed run, put the rank's own state, saved beside the model by ``save`` on that
    rank, in place of rank 0's (from the model's file): its random generators' states, its envs' snapshot and last
    observations, its per-env state (``_per_rank_attributes``). Without that file (a save called on rank 0 alone,
    or a model saved by a single process), the rank draws new random streams of its own, its per-env exploration
    state is drawn anew, its envs start new episodes, and a warning says so.

    :return: Whether the rank found its own state
    """
    sidecar = rank_file(path, "zip", model._ranks.rank, "pt") if isinstance(path, (str, pathlib.Path)) else None
    if sidecar is not None and sidecar.exists():
        state = th.load(sidecar, map_location=model.device, weights_only=False)
        for name, value in state.items():
            setattr(model, name, value)
        return True
    warnings.warn(
        f"Rank {model._ranks.rank} found no state of its own beside {path} (saved by rank 0 alone, or by a single "
        "process): it draws new random streams, new per-env exploration state and new episodes, where the other "
        "ranks' differ. Call save() on every rank (as SB3's callbacks do) for an exact resume"
    )
    model.set_random_seed((model.seed or 0) + model.num_timesteps)
    model._setup_exploration()
    model._rng_states = model._env_snapshot = model._last_obs = None
    return False


SelfCheckpointing = TypeVar("SelfCheckpointing", bound="Checkpointing")


class Checkpointing:
    """
    SB3's ``save``, ``load``, ``save_replay_buffer`` and ``load_replay_buffer`` for the algorithms of this package
    (a mixin of :class:`~sb3_fasttd3.common.off_policy_algorithm.FastOffPolicyAlgorithm`): files written atomically,
    checked before they are loaded, carrying what an exact resume needs, and written by rank 0 alone in a
    distributed run. The algorithm lists in ``_runtime_attributes`` what it rebuilds instead of saving.
    """

    #: Set by save() for the file only: the random generators' states and the envs' snapshot
    _rng_states: dict[str, Any] | None = None
    _env_snapshot: bytes | None = None
    #: The file the last save() wrote (named when training diverges)
    _last_checkpoint: str | None = None

    def _excluded_save_params(self) -> list[str]:
        excluded = [*super()._excluded_save_params(), *self._runtime_attributes]
        excluded += [name for name, value in vars(self).items() if isinstance(value, CompiledFunction)]
        # Tensor-step envs leave device tensors there, which must not be pickled
        last_obs = self._last_obs
        if isinstance(last_obs, th.Tensor) or (
            isinstance(last_obs, dict) and any(isinstance(v, th.Tensor) for v in last_obs.values())
        ):
            excluded.append("_last_obs")
        return excluded

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``, plus what an exact resume needs (the random generators' states, the envs' snapshot where
        they have one, the position in the current rollout), written to a temporary file renamed into place: a
        crash or Ctrl-C during a save leaves the previous file intact. In a distributed run rank 0 writes the model
        (the ranks hold the same one), and every other rank that calls ``save`` writes its own random streams, envs
        and per-env state beside it (``<name>.rank<r>.pt``), which ``load`` on that rank restores. No collective is
        made: a save called on rank 0 alone does not wait for the others.
        """
        if not self._ranks.is_main:
            if isinstance(path, (str, pathlib.Path)):
                with resume_state_attached(self):
                    names = ("_rng_states", "_env_snapshot", *self._per_rank_attributes)
                    state = {name: getattr(self, name) for name in names}
                    write_atomically(rank_file(path, "zip", self._ranks.rank, "pt"), "pt", lambda file: th.save(state, file))
            return
        save = super().save
        with resume_state_attached(self):
            written = write_atomically(path, "zip", lambda file: save(file, exclude, include))
        self._last_checkpoint = written or self._last_checkpoint

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        SB3's ``save_replay_buffer``, written to a temporary file renamed into place (never half-written). In a
        distributed run each rank holds its own envs' transitions: rank 0 writes its buffer to ``path``, every other
        rank that calls it to ``<name>.rank<r>.pkl`` beside it.
        """
        if self._ranks.is_main:
            write_atomically(path, "pkl", super().save_replay_buffer)
        elif isinstance(path, (str, pathlib.Path)):
            write_atomically(rank_file(path, "pkl", self._ranks.rank, "pkl"), "pkl", super().save_replay_buffer)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfCheckpointing],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfCheckpointing:
        """
        SB3's ``load``, after checking the file (a checkpoint of this algorithm in this package's format, for the
        env's spaces). With ``force_reset=False`` and an env that was snapshotted at save time, the envs are put
        back into their saved state, so that ``learn(n, reset_num_timesteps=False)`` continues the saved run
        exactly on CPU; the random generators' states are restored too.

        A loaded model trains data-parallel when it is loaded under a launch of several ranks, whatever the run
        that saved it (``distributed="auto"``; pass ``distributed=...`` to decide otherwise).
        """
        kwargs.setdefault("distributed", "auto")
        if isinstance(path, (str, pathlib.Path)) and final_path(path, "zip").parent.is_dir():
            # A run resumed from its folder: the temporary files of a save killed there go
            remove_abandoned_temporaries(final_path(path, "zip").parent)
        wrapped_env = cls._wrap_env(maybe_make_env(env, 0), 0) if env is not None else None
        spaces_of = (None, None) if wrapped_env is None else (wrapped_env.observation_space, wrapped_env.action_space)
        check_checkpoint(path, cls.__name__, *spaces_of)
        custom_objects = {**earlier_layout(path), **(custom_objects or {})}
        model = super().load(path, wrapped_env, device, custom_objects, print_system_info, force_reset, **kwargs)
        # A rank that found no state of its own has said that its envs start new episodes: no second warning
        reseeded = not model._ranks.is_main and not restore_rank_state(model, path)
        restore_resume_state(model, force_reset or reseeded)
        if "v_min" in kwargs or "v_max" in kwargs:
            apply_support_arguments(model)
        return model

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved with ``save_replay_buffer`` (on any device) onto this model's device. In a
        distributed run, a rank other than 0 loads the buffer it saved itself (``<name>.rank<r>.pkl``) where there
        is one, else rank 0's (``path``): it then starts from rank 0's transitions, and samples its own batches
        from them (its random streams are its own).

        :param path: Path to the pickled replay buffer
        :param truncate_last_traj: Unused (only meaningful for ``HerReplayBuffer``)
        :raises CheckpointError: For a file that is not a replay buffer, a truncated one, or one of another model
        """
        if not self._ranks.is_main and isinstance(path, (str, pathlib.Path)):
            own = rank_file(path, "pkl", self._ranks.rank, "pkl")
            path = own if own.exists() else path
        with replay_buffer_file(path):
            super().load_replay_buffer(path, truncate_last_traj)
        check_replay_buffer(self.replay_buffer, path, self.n_envs, self.observation_space, self.policy.action_dim)
        self.replay_buffer.to(self.device)


def apply_support_arguments(model: Any) -> None:
    """
    Give a model loaded with ``v_min`` / ``v_max`` arguments that support: a fitted one is refitted at its next
    gradient step; fixed bounds replace the saved atoms of the critics and their targets, after a check that they
    hold the rewards the model has already seen (its replay buffer holds them, and a fitted support held them).

    :raises ValueError: For bounds that are not both ``"auto"`` or both numbers in order, or that cannot hold the
        rewards already seen
    """
    checker = ArgumentChecker(type(model).__name__)
    check_support(checker, model.v_min, model.v_max, model.policy_kwargs)
    checker.raise_problems()
    if model.v_min == "auto":
        return
    scale = model.reward_scaler.scale() if model.normalize_reward else 1.0
    low, high = (model.reward_range * scale).tolist()
    if low < model.v_min or high > model.v_max:
        raise ValueError(
            f"The support [v_min={model.v_min}, v_max={model.v_max}] cannot hold the rewards this {type(model).__name__} "
            f"model has already seen, from {low:.4g} to {high:.4g} (in the critics' units): each one outside it would be "
            "clipped even as a one-step return. Pass bounds around that range, or v_min='auto', v_max='auto'"
        )
    support = make_support(model.v_min, model.v_max, model.num_atoms, model.device)
    model.critic.support.copy_(support)
    model.critic_target.support.copy_(support)
