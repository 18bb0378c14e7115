# FastTD3 with SimbaV2 networks, sized for a CPU: the reference's SimbaV2 recipe (actor 1 block, critic
# 2 blocks, learning rate 3e-4 decayed by a cosine to 3e-5, no weight decay) at widths a CPU update
# affords, on the settings of fasttd3.yml for each task (envs, gradient steps, batch, support).
#   python -m rl_zoo3.train --algo fasttd3 --env <id> -conf sb3_fasttd3.hyperparams.fasttd3_simbav2
# The paper-scale recipe (batch 8192, widths 512 / 256) for GPUs: fasttd3_simbav2_gpu.yml.

# Solved (> -250) by 20k transitions (tests/test_simba.py)
Pendulum-v1:
  n_timesteps: !!float 2e4
  policy: 'SimbaV2Policy'
  n_envs: 16
  batch_size: 512
  v_min: -1600.0
  v_max: 0.0
  policy_kwargs: "dict(net_arch=dict(pi=[64], qf=[128, 128]), optimizer_kwargs=dict(weight_decay=0.0))"

# benchmarks/README.md, "SimbaV2 against the MLP"
HalfCheetah-v5:
  n_timesteps: !!float 1e6
  policy: 'SimbaV2Policy'
  n_envs: 32
  gradient_steps: 4
  batch_size: 1024
  learning_rate: !!float 3e-4
  v_min: -250.0
  v_max: 1250.0
  policy_kwargs: &recipe "dict(net_arch=dict(pi=[128], qf=[128, 128]), learning_rate_end=3e-5, optimizer_kwargs=dict(weight_decay=0.0))"

# benchmarks/README.md, "SimbaV2 against the MLP"
Humanoid-v5:
  n_timesteps: !!float 3e6
  policy: 'SimbaV2Policy'
  n_envs: 32
  gradient_steps: 2
  batch_size: 2048
  learning_rate: !!float 3e-4
  v_min: -100.0
  v_max: 1000.0
  policy_kwargs: *recipe
