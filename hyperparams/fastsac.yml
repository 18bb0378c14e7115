# FastSAC hyperparameters in RL Zoo's format, for a 2-core CPU: python -m rl_zoo3.train --algo fastsac --env <id>
# Paper-scale settings for GPUs: -conf sb3_fasttd3.hyperparams.fastsac_gpu
# FastTD3's CPU settings (fasttd3.yml) with FastSAC's own: the temperature learned from 0.001 toward -dim(A) (the defaults);
# the exploration comes from the policy (no std_min/std_max). Counts follow SB3: transitions summed over envs.
# Results: benchmarks/README.md, "FastSAC against FastTD3".

# Solved (> -250) by 20k transitions (tests/test_learning.py)
Pendulum-v1:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  n_envs: 16
  batch_size: 512
  v_min: -1600.0
  v_max: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"

# The MuJoCo v5 tasks: FastTD3's CPU setting (32 envs, 4 gradient steps of 1024 per vector step)
Hopper-v5: &mujoco-cpu
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_envs: 32
  gradient_steps: 4
  batch_size: 1024
  v_min: -100.0
  v_max: 500.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]))"

HalfCheetah-v5:
  <<: *mujoco-cpu
  v_min: -250.0
  v_max: 1250.0

Walker2d-v5:
  <<: *mujoco-cpu
  v_min: -100.0
  v_max: 600.0

Ant-v5:
  <<: *mujoco-cpu
  v_min: -250.0
  v_max: 800.0

Humanoid-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  v_min: -100.0
  v_max: 1000.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"

HumanoidStandup-v5:
  <<: *mujoco-cpu
  gradient_steps: 2
  batch_size: 2048
  n_timesteps: !!float 3e6
  normalize_reward: true
  v_min: -250.0
  v_max: 1250.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"
