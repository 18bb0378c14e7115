"""
Settings for the tasks that have no tuned entry.

``CPU`` is the one set of settings measured for MuJoCo-sized tasks on a CPU (``benchmarks/README.md``, "Defaults
across the MuJoCo v5 suite"): with the fitted support (the default ``v_min="auto"``, ``v_max="auto"``) nothing in it
depends on the task::

    from stable_baselines3.common.env_util import make_vec_env
    from sb3_fasttd3 import FastTD3
    from sb3_fasttd3.presets import CPU, CPU_N_ENVS

    model = FastTD3("MlpPolicy", make_vec_env("Hopper-v5", n_envs=CPU_N_ENVS), **CPU)

The constructor's own defaults are the paper's GPU settings (batch 32768, wide networks, thousands of envs).
"""

#: The number of envs the CPU settings were measured with
CPU_N_ENVS = 32
#: FastTD3 arguments for a CPU: 8 gradient steps of 512 samples per vector step (as Hopper's, Walker2d's and HalfCheetah's:
#: the samples per transition of 4 of 1024 in twice the updates), 256-wide networks, and 10,000 transitions of random
#: actions first (after the default's 320, some HalfCheetah seeds flip onto their back). FastSAC takes them too; its
#: own entries, measured with 4 of 1024, keep that.
CPU = dict(
    gradient_steps=8,
    batch_size=512,
    learning_starts=10_000,
    policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[256, 256])),
)
