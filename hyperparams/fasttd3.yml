# FastTD3 hyperparameters in RL Zoo's format, tuned for a CPU machine (2 cores, AMX bf16):
#   python -m rl_zoo3.train --algo fasttd3 --env <id>
# Paper-scale settings for GPUs (batch 32768, 1024+ envs): -conf sb3_fasttd3.hyperparams.gpu
# Counts follow SB3: n_timesteps, buffer_size and learning_starts are transitions summed over envs;
# buffer_size defaults to 10240 transitions per env and learning_starts to 10 vector steps.
# Each entry's comment gives what it reached, in how much training wall-clock, on which machine;
# the runs, commands and CSVs are in benchmarks/README.md and benchmarks/results/.
# "2-core CPU" below: Intel Xeon (AMX, avx512-bf16), 2 cores, 24 GiB, torch 2.13.0 CPU, 1 torch
# thread per run, two runs side by side.

# Solved (> -250) by 20k transitions in 35-60 s, seeds 0-4 (tests/test_learning.py)
Pendulum-v1:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  n_envs: 16
  batch_size: 512
  v_min: -1600.0
  v_max: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"

# The MuJoCo v5 locomotion tasks: 32 envs, 4 gradient steps of 1024 samples per vector step
# (128 gradient samples per transition, as SB3's TD3 spends 256), small bf16 networks.
# 2-core CPU, 600 s: seed 0 2781 at 540 s (127k transitions); seed 1 stuck near the balancing
# optimum (429 at 600 s). With 2 steps of 2048 (the previous setting): best 424 in 600 s (seed 0);
# with 8 envs and 2 steps of 512: 1032 / 2572 (seeds 0 / 1). SB3 TD3 (zoo): best 361 in 1800 s
Hopper-v5: &mujoco-cpu
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_envs: 32
  gradient_steps: 4
  batch_size: 1024
  v_min: -100.0
  v_max: 500.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]))"

# 10000 random transitions before learning (the paper's 10 vector steps of 1024 envs; the default here would be
# 320): on the fp32 machine (2 cores, no bf16 units, about a third of the AMX machine's updates per second), 600 s,
# seeds 0-7 side by side with the entry without it: worst seed 2342 against 1087 (seed 2 flipped onto its back
# without it), IQM 3983 against 3233, median 3977 against 3289 (benchmarks/README.md, "Learning across seeds").
# Without it, on the AMX machine, seeds 0-4: 5000 at 480 / 240 / not reached (1736 at 540 s) / 480 / 540 s;
# with 2 steps of 2048 (an older setting): 5000 at 960 s / 720 s (seeds 0 / 1), 6392 at 1800 s.
# SB3 TD3 (zoo) 5000 at 1560 s / 1320 s (seeds 0 / 1), SB3 SAC (zoo) 5014 at 1800 s / 4333 at 1800 s (AMX machine).
HalfCheetah-v5:
  <<: *mujoco-cpu
  learning_starts: 10000
  v_min: -250.0
  v_max: 1250.0

# TD3's target policy smoothing (target_policy_noise=0.2) tried against the falls after the plateau, not adopted:
# fp32 machine, 1800 s, seeds 0-2: 3549 / 3428 / 2026 against 1522 / 3036 / 4020, as many falls below 1000 after
# passing 2000 (6 of 37 evaluations against 7 of 40); benchmarks/README.md, "Target policy smoothing".
# AMX machine, 600 s: seed 0 3048 (126k transitions); seed 1 stuck at about 450.
# With 2 steps of 2048: 1583 at 600 s (seed 0); with 8 envs and 2 steps of 512: 1076 / 2242 (seeds 0 / 1).
# SB3 TD3 (zoo): best 1246 in 1800 s
Walker2d-v5:
  <<: *mujoco-cpu
  v_min: -100.0
  v_max: 600.0

# 2-core CPU, seed 0: 4607 at 600 s (106k transitions); with 2 steps of 2048: 4316
Ant-v5:
  <<: *mujoco-cpu
  v_min: -250.0
  v_max: 800.0

# 2 steps of 2048 (4 steps of 1024 not tried on Humanoid). 2-core CPU, seeds 0 / 1: 1000 at 1680 / 1680 s,
# 3000 at 2400 / 2040 s, 5000 at 3240 / 2520 s (391k / 259k transitions), 5168 / 5319 at 3600 s
Humanoid-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  v_min: -100.0
  v_max: 1000.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# Rewards of order 100 per step: scaled by the running return std into the default support.
# 2-core CPU, seed 0, 600 s: best 63852 at 360 s, 28838 at 600 s (68k transitions): noisy, short run
HumanoidStandup-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  normalize_reward: true
  v_min: -250.0
  v_max: 1250.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# EnvPool backend (pip install 'sb3-fasttd3[envpool]'): --env envpool/<task>. The same MuJoCo models
# and settings as the gymnasium entries above (not trained separately: on Humanoid at 16 envs learn() was no
# faster with EnvPool than with DummyVecEnv, at 64-128 envs 1.1-1.2x; see benchmarks/README.md)
envpool/HalfCheetah-v5:
  <<: *mujoco-cpu
  learning_starts: 10000
  v_min: -250.0
  v_max: 1250.0

envpool/Humanoid-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  v_min: -100.0
  v_max: 1000.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# EnvPool's port of Playground's T1 humanoid: asymmetric state / privileged_state observations.
# CPU-sized version of the paper's Playground settings (gamma 0.97, support +-10).
# 2-core CPU, seed 0, 1500 s (365k transitions): best 2.48, final 0.53 (standing still with zero actions
# gives about 0.5 before falling): not learned yet at this budget; the paper trains it on a GPU with 1024 envs
envpool/T1JoystickFlatTerrain-v1: &playground-cpu
  n_timesteps: !!float 2e6
  policy: 'MultiInputPolicy'
  n_envs: 64
  batch_size: 2048
  gamma: 0.97
  v_min: -10.0
  v_max: 10.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# The T1 settings, not trained separately
envpool/T1JoystickRoughTerrain-v1:
  <<: *playground-cpu

envpool/G1JoystickFlatTerrain-v1:
  <<: *playground-cpu

envpool/G1JoystickRoughTerrain-v1:
  <<: *playground-cpu

# Playground's own T1/G1 humanoids (JAX on CPU; robot files from the packaged menagerie, no download): the EnvPool
# port's settings, with pushes and domain randomisation off as in the reference (env_kwargs domain_randomization /
# push_perturbations turn them on). 2-core CPU without AMX, seed 0, 600 s beside the EnvPool run: 22k transitions
# (JAX compiled for the first 156 s), training return 0.001 against EnvPool's 0.008 (32k): neither learned yet
playground/T1JoystickFlatTerrain:
  <<: *playground-cpu

playground/T1JoystickRoughTerrain:
  <<: *playground-cpu

playground/G1JoystickFlatTerrain:
  <<: *playground-cpu

playground/G1JoystickRoughTerrain:
  <<: *playground-cpu

# MuJoCo Playground backend (pip install 'sb3-fasttd3[playground]', JAX): --env playground/<task>.
# dm_control-suite tasks run offline; on CPU use env_kwargs config_overrides={"impl": "jax"} (the default).
# 2-core CPU, seed 0: 301 at 600 s (148k transitions, JAX's first JIT of about 45 s included), still rising
playground/CheetahRun:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_envs: 64
  batch_size: 2048
  gamma: 0.99
  n_steps: 3
  v_min: -500.0
  v_max: 500.0
  std_min: 0.1
  target_policy_noise: 0.1
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"
