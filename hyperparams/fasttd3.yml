# FastTD3 hyperparameters in RL Zoo's format, tuned on a 2-core CPU: python -m rl_zoo3.train --algo fasttd3 --env <id>
# Paper-scale settings for GPUs (batch 32768, 1024+ envs): -conf sb3_fasttd3.hyperparams.gpu
# Counts follow SB3: n_timesteps, buffer_size and learning_starts are transitions summed over envs.
# What each entry reached, on which machine: benchmarks/README.md, "Shipped RL Zoo entries" and the tables it names.

# Solved (> -250) by 20k transitions on seeds 0-4 (tests/test_learning.py)
Pendulum-v1:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  n_envs: 16
  batch_size: 512
  v_min: -1600.0
  v_max: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"

# The MuJoCo v5 setting: 32 envs, 8 gradient steps of 512 per vector step, one update per 4 transitions; Ant, not
# screened with it yet, keeps 4 steps of 1024, the same samples in half the updates (benchmarks/README.md, "Learning on
# MuJoCo", "Hopper and Walker2d past the plateau" and "Per unit of work")
Hopper-v5: &mujoco-cpu
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_envs: 32
  gradient_steps: 8
  batch_size: 512
  v_min: -100.0
  v_max: 500.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]))"

# 10000 random transitions first: fewer seeds flip onto their backs (benchmarks/README.md, "Learning across seeds");
# 8 steps of 512 raised all 8 seeds at 150k transitions over 4 of 1024 (benchmarks/README.md, "Per unit of work")
HalfCheetah-v5:
  <<: *mujoco-cpu
  learning_starts: 10000
  v_min: -250.0
  v_max: 1250.0

# A longer horizon (the support scaled with 1 / (1 - gamma)) and the actor at a third of the critics' rate: the
# slowest of 6 seeds past 2000 by 110k transitions, not 180k (benchmarks/README.md, "Hopper and Walker2d past the plateau")
Walker2d-v5:
  <<: *mujoco-cpu
  gamma: 0.995
  v_min: -200.0
  v_max: 1200.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]), actor_learning_rate=1e-4)"

# benchmarks/README.md, "Learning on MuJoCo"
Ant-v5:
  <<: *mujoco-cpu
  gradient_steps: 4
  batch_size: 1024
  v_min: -250.0
  v_max: 800.0

# 2 gradient steps of 2048 and a larger critic (benchmarks/README.md, "Learning on MuJoCo")
Humanoid-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  v_min: -100.0
  v_max: 1000.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# Rewards of order 100 per step, scaled by the running return std into the support (benchmarks/README.md, "Learning on MuJoCo")
HumanoidStandup-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  normalize_reward: true
  v_min: -250.0
  v_max: 1250.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

# EnvPool backend (pip install 'sb3-fasttd3[envpool]', --env envpool/<task>): the gymnasium entries' settings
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

# EnvPool's port of Playground's T1 (state / privileged_state): the paper's Playground settings, CPU-sized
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

# Playground's humanoids (JAX), pushes and randomisation off (benchmarks/README.md, "Playground humanoids")
playground/T1JoystickFlatTerrain:
  <<: *playground-cpu

playground/T1JoystickRoughTerrain:
  <<: *playground-cpu

playground/G1JoystickFlatTerrain:
  <<: *playground-cpu

playground/G1JoystickRoughTerrain:
  <<: *playground-cpu

# MuJoCo Playground backend (pip install 'sb3-fasttd3[playground]'), offline dm_control-suite task (benchmarks/README.md)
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
