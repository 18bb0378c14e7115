"""Cross-check of two implementations of the T1 humanoid task: MuJoCo Playground's (JAX, MJX) and EnvPool's C++ port.

Both run ``T1JoystickFlatTerrain`` with observation noise, pushes and domain randomisation off (EnvPool's port has
no domain randomiser). EnvPool draws its own random initial state, which it does not expose; this script rebuilds
that state in Playground from EnvPool's first privileged observation, which holds it (joint angles and velocities,
root height; gravity; the command; the gait phase, whose rate comes from the second step's observation):

- ``qpos``: the home keyframe's root position with the observed root height (the reset's x/y offset leaves a
  flat-terrain episode unchanged), its orientation turned by the reset's yaw (the angle between the angular
  velocity seen in the world, ``global_angvel``, and in the body, ``gyro``), the observed joint angles;
- ``qvel``: the observed joint velocities, and the root's 6 velocities solved from the ``local_linvel`` and
  ``gyro`` sensors (linear in them) with MuJoCo;
- the command and the phase rate in the task's ``info``.

Then both step under the same actions, and the script prints, per observation block, the largest absolute
difference over the first steps, the same for the reward and its terms (EnvPool's ``info["reward_<term>"]``
against Playground's ``metrics["reward/<term>"]``), and whether terminations agree.

    python benchmarks/playground_crosscheck.py --steps 50 --seeds 0 1 2
"""

import argparse
import time

import numpy as np

# Blocks of T1's observations (Playground's t1/joystick.py _get_obs): (name, start, end)
STATE_BLOCKS = [
    ("linvel", 0, 3),
    ("gyro", 3, 6),
    ("gravity", 6, 9),
    ("command", 9, 12),
    ("joint_angles", 12, 35),
    ("joint_vel", 35, 58),
    ("last_act", 58, 81),
    ("phase", 81, 85),
]
PRIVILEGED_BLOCKS = [
    ("gyro", 85, 88),
    ("accelerometer", 88, 91),
    ("gravity", 91, 94),
    ("linvel", 94, 97),
    ("global_angvel", 97, 100),
    ("joint_angles", 100, 123),
    ("joint_vel", 123, 146),
    ("root_height", 146, 147),
    ("actuator_force", 147, 170),
    ("contact", 170, 172),
    ("feet_vel", 172, 178),
    ("feet_air_time", 178, 180),
]
WINDOWS = (1, 5, 20)


def root_velocity(mj_model, qpos: np.ndarray, joint_vel: np.ndarray, linvel: np.ndarray, gyro: np.ndarray):
    """The free joint's 6 velocities that give these ``local_linvel`` and ``gyro`` readings (both linear in them)."""
    import mujoco

    data = mujoco.MjData(mj_model)

    def sensors(root: np.ndarray) -> np.ndarray:
        data.qpos[:] = qpos
        data.qvel[:] = np.concatenate([root, joint_vel])
        mujoco.mj_forward(mj_model, data)
        return np.concatenate([data.sensor("local_linvel").data, data.sensor("gyro").data])

    offset = sensors(np.zeros(6))
    columns = np.stack([sensors(np.eye(6)[i]) - offset for i in range(6)], axis=1)
    return np.linalg.solve(columns, np.concatenate([linvel, gyro]) - offset)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="EnvPool seeds (initial states)")
    parser.add_argument("--action-scale", type=float, default=0.3, help="actions ~ clip(scale * N(0, 1), -1, 1)")
    args = parser.parse_args()

    import envpool
    import jax
    import jax.numpy as jnp
    import mujoco

    from sb3_fasttd3.envs.playground import make_playground_env

    started = time.perf_counter()
    playground = make_playground_env(
        "T1JoystickFlatTerrain", n_envs=1, config_overrides={"noise_config.level": 0.0}, verbose=1
    )
    env = playground.env
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    template = reset(jax.random.PRNGKey(0))
    step(template, jnp.zeros(env.action_size)).obs["state"].block_until_ready()
    print(f"Playground T1 compiled in {time.perf_counter() - started:.0f} s (reset and step, one env)")
    default_pose = np.asarray(env._default_pose)
    home = np.asarray(env._init_q)
    scales = env._config.reward_config.scales

    diffs: dict[str, list[np.ndarray]] = {}
    done_agree, ended_at = [], []
    for seed in args.seeds:
        pool = envpool.make(
            "T1JoystickFlatTerrain-v1",
            env_type="gymnasium",
            num_envs=1,
            seed=seed,
            noise_level=0.0,
            push_enable=False,
            max_episode_steps=args.steps + 1,
        )
        obs, _ = pool.reset()
        rng = np.random.default_rng(seed)
        actions = np.clip(args.action_scale * rng.standard_normal((args.steps, env.action_size)), -1, 1).astype(np.float32)
        pool_steps = [pool.step(actions[t : t + 1]) for t in range(args.steps)]
        state, privileged = obs["state"][0], obs["privileged_state"][0]
        qpos = home.copy()
        qpos[2] = privileged[146]
        # The reset's yaw, from the angular velocity seen in the world (global_angvel) and in the body (gyro) frames
        yaw = np.arctan2(privileged[98], privileged[97]) - np.arctan2(privileged[86], privileged[85])
        yaw_quat, root_quat = np.zeros(4), np.zeros(4)
        mujoco.mju_axisAngle2Quat(yaw_quat, np.array([0.0, 0.0, 1.0]), yaw)
        mujoco.mju_mulQuat(root_quat, home[3:7], yaw_quat)
        qpos[3:7] = root_quat
        qpos[7:] = privileged[100:123] + default_pose
        joint_vel = privileged[123:146]
        qvel = np.concatenate([root_velocity(env.mj_model, qpos, joint_vel, privileged[94:97], privileged[85:88]), joint_vel])
        # Both show the phase before the step's update: the second step's observation shows one increment
        phase0 = np.array([0.0, np.pi])
        second = pool_steps[1][0]["state"][0]
        phase_dt = np.mod(np.arctan2(second[83], second[81]) - phase0[0], 2 * np.pi)
        data = template.data.replace(
            qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32), ctrl=jnp.asarray(qpos[7:], jnp.float32)
        )
        info_pg = dict(
            template.info,
            command=jnp.asarray(state[9:12], jnp.float32),
            phase_dt=jnp.asarray([phase_dt], jnp.float32),
            phase=jnp.asarray(phase0, jnp.float32),
        )
        current = template.replace(data=data, info=info_pg)
        rows: dict[str, list[float]] = {}
        for t in range(args.steps):
            current = step(current, jnp.asarray(actions[t]))
            pool_obs, pool_reward, terminated, _, pool_info = pool_steps[t]
            pg_state, pg_priv = np.asarray(current.obs["state"]), np.asarray(current.obs["privileged_state"])
            for name, start, end in STATE_BLOCKS:
                difference = np.abs(pg_state[start:end] - pool_obs["state"][0][start:end]).max()
                rows.setdefault(f"state/{name}", []).append(difference)
            for name, start, end in PRIVILEGED_BLOCKS:
                rows.setdefault(f"privileged_state/{name}", []).append(
                    np.abs(pg_priv[start:end] - pool_obs["privileged_state"][0][start:end]).max()
                )
            rows.setdefault("reward", []).append(abs(float(current.reward) - float(pool_reward[0])))
            for term in scales:
                if scales[term] != 0.0 and f"reward_{term}" in pool_info:
                    # Both hold the scaled terms, before the sum's scaling by dt
                    difference = abs(float(current.metrics[f"reward/{term}"]) - float(pool_info[f"reward_{term}"][0]))
                    rows.setdefault(f"reward/{term}", []).append(difference)
            pg_done = bool(current.done > 0.5)
            done_agree.append(pg_done == bool(terminated[0]))
            if pg_done or terminated[0]:
                ended_at.append((seed, t + 1, pg_done, bool(terminated[0])))
                break
        for key, values in rows.items():
            diffs.setdefault(key, []).append(np.asarray(values))

    print(f"\nT1JoystickFlatTerrain, seeds {args.seeds}, actions clip({args.action_scale} N(0,1)):")
    print("largest |Playground - EnvPool| per block")
    print("\n| quantity | step 1 | steps 1-5 | steps 1-20 | " + f"steps 1-{args.steps} |")
    print("|---|---|---|---|---|")
    for key, runs in diffs.items():
        cells = []
        for window in (*WINDOWS, args.steps):
            values = [run[:window].max() for run in runs if len(run)]
            cells.append(f"{max(values):.2g}" if values else "-")
        print(f"| {key} | " + " | ".join(cells) + " |")
    print(f"\nterminations agree on {sum(done_agree)}/{len(done_agree)} steps")
    print(f"episodes ended (seed, step, Playground, EnvPool): {ended_at}")


if __name__ == "__main__":
    main()
