# Paper-scale FastTD3 settings for one GPU (Seo et al., 2025): the paper's architecture
# (actor 512-256-128, critic 1024-512-256, 101 atoms), batch 32768, 10240 transitions per env.
#   python -m rl_zoo3.train --algo fasttd3 --env <id> -conf sb3_fasttd3.hyperparams.gpu --device cuda
# Not measured yet (benchmarks/README.md, "GPU runs").

# Playground, the paper's settings (1024 envs, gamma 0.97, support +-10); packaged robot files, pushes off
playground/T1JoystickFlatTerrain: &playground-gpu
  n_timesteps: !!float 1e8
  policy: 'MultiInputPolicy'
  n_envs: 1024
  batch_size: 32768
  gamma: 0.97
  v_min: -10.0
  v_max: 10.0
  compile: 'reduce-overhead'

playground/T1JoystickRoughTerrain:
  <<: *playground-gpu

playground/G1JoystickFlatTerrain:
  <<: *playground-gpu

playground/G1JoystickRoughTerrain:
  <<: *playground-gpu

# The paper's example config for dm_control-suite tasks
playground/CheetahRun:
  <<: *playground-gpu
  policy: 'MlpPolicy'
  gamma: 0.99
  n_steps: 3
  v_min: -500.0
  v_max: 500.0
  std_min: 0.1
  target_policy_noise: 0.1

# EnvPool humanoids simulated on the GPU machine's CPU cores (128 envs, as for HumanoidBench)
envpool/Humanoid-v5: &envpool-gpu
  n_timesteps: !!float 1e7
  policy: 'MlpPolicy'
  n_envs: 128
  batch_size: 32768
  v_min: -250.0
  v_max: 1000.0
  compile: 'reduce-overhead'

envpool/T1JoystickFlatTerrain-v1:
  <<: *envpool-gpu
  policy: 'MultiInputPolicy'
  gamma: 0.97
  v_min: -10.0
  v_max: 10.0
