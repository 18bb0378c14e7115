# FastTD3 hyperparameters in RL Zoo's format (python -m rl_zoo3.train --algo fasttd3 --env <id>).
# Counts follow SB3: n_timesteps, buffer_size and learning_starts are transitions summed over envs;
# buffer_size defaults to 10240 transitions per env and learning_starts to 10 vector steps.

# Solved (> -250) by 20k transitions in 35-60 s on a 2-core CPU, seeds 0-4 (benchmarks/README.md)
Pendulum-v1:
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  n_envs: 16
  batch_size: 512
  v_min: -1600.0
  v_max: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"

HalfCheetah-v5:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_envs: 16
  batch_size: 2048
  v_min: -250.0
  v_max: 1250.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[512, 512, 256]))"
