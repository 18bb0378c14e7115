"""Snapshots of the envs' state, saved with a model so that a resumed run continues the same episodes.

Which envs can be snapshotted:

- tensor-step envs (:class:`~sb3_fasttd3.common.vec_env.TensorVecEnv`) that implement
  ``state_dict()`` / ``load_state_dict()`` (:class:`~sb3_fasttd3.envs.BatchedPendulumEnv` does);
- SB3's ``DummyVecEnv`` of gymnasium envs: every wrapper's plain attributes (step counters of
  ``TimeLimit``, ``Monitor``'s episode records...), the env's random generator, its plain attributes
  (classic-control states), and for MuJoCo envs the whole ``MjData`` (the simulator's state with its
  warm start and derived quantities, which the envs' rewards read; about 0.7 MB an env, 40-60 kB compressed).

Other VecEnvs (SubprocVecEnv, EnvPool, MuJoCo Playground) have no snapshot: a resumed run resets them.
"""

import copy
import pickle
import zlib
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_fasttd3.common.vec_env import TensorVecEnv

#: Types of the attributes a snapshot copies (state such as counters and arrays, not handles or models)
_PLAIN = (bool, int, float, str, np.ndarray, np.generic)


def _plain(value: Any) -> bool:
    if isinstance(value, (list, tuple)):
        return all(_plain(item) for item in value)
    return value is None or isinstance(value, _PLAIN)


def _layer_state(layer: Any) -> dict[str, Any]:
    state = {"attributes": {name: copy.deepcopy(value) for name, value in vars(layer).items() if _plain(value)}}
    random = vars(layer).get("_np_random")
    if isinstance(random, np.random.Generator):
        state["np_random"] = copy.deepcopy(random.bit_generator.state)
    data = vars(layer).get("data")
    if type(data).__name__ == "MjData":
        state["mujoco_data"] = pickle.dumps(data)
    return state


def _restore_layer(layer: Any, state: dict[str, Any]) -> None:
    for name, value in state["attributes"].items():
        setattr(layer, name, copy.deepcopy(value))
    if "np_random" in state:
        layer.np_random.bit_generator.state = copy.deepcopy(state["np_random"])
    if "mujoco_data" in state:
        import mujoco

        mujoco.mj_copyData(layer.data, layer.model, pickle.loads(state["mujoco_data"]))


def _layers(env: gym.Env) -> list[Any]:
    """:return: The wrappers of ``env`` from the outside in, then the env itself."""
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def snapshot_vec_env(env: VecEnv | None) -> bytes | None:
    """
    :return: A snapshot of the envs' state, pickled and compressed, or None where the env cannot be
        snapshotted. Bytes rather than the dict itself: SB3 writes a model's dict attributes into its JSON
        ``data`` file a second time as text, where a raw ``MjData`` (mostly zeros) took four times its bytes
        (a model of 32 HalfCheetah envs saved 122 MB); compressed, an env's ``MjData`` takes about 40 kB.
    """
    if isinstance(env, TensorVecEnv):
        try:
            snapshot = {"kind": "tensor", "class": type(env).__name__, "state": env.state_dict()}
        except NotImplementedError:
            return None
    elif isinstance(env, DummyVecEnv):
        snapshot = {
            "kind": "dummy",
            "layers": [[type(layer).__name__ for layer in _layers(inner)] for inner in env.envs],
            "states": [[_layer_state(layer) for layer in _layers(inner)] for inner in env.envs],
            "buf": {name: copy.deepcopy(getattr(env, name)) for name in ("buf_obs", "buf_dones", "buf_rews", "buf_infos")},
        }
    else:
        return None
    return zlib.compress(pickle.dumps(snapshot), 1)


def restore_vec_env(env: VecEnv, snapshot: bytes | dict[str, Any]) -> str | None:
    """
    Put the envs back into the state of ``snapshot``.

    :param snapshot: From :func:`snapshot_vec_env` (or the uncompressed dict that earlier versions saved)
    :return: None if restored, else why not (another kind of env, other wrappers, another number of envs)
    """
    if isinstance(snapshot, bytes):
        snapshot = pickle.loads(zlib.decompress(snapshot))
    if snapshot["kind"] == "tensor":
        if not isinstance(env, TensorVecEnv) or type(env).__name__ != snapshot["class"]:
            return f"the snapshot is of a {snapshot['class']}, the env is a {type(env).__name__}"
        env.load_state_dict(snapshot["state"])
        return None
    if not isinstance(env, DummyVecEnv):
        return f"the snapshot is of a DummyVecEnv, the env is a {type(env).__name__}"
    layers = [[type(layer).__name__ for layer in _layers(inner)] for inner in env.envs]
    if layers != snapshot["layers"]:
        return f"the snapshot's envs are {snapshot['layers']}, the env's are {layers}"
    for inner, states in zip(env.envs, snapshot["states"]):
        for layer, state in zip(_layers(inner), states):
            _restore_layer(layer, state)
    for name, value in snapshot["buf"].items():
        setattr(env, name, copy.deepcopy(value))
    return None
