# Paper-scale FastSAC settings for one GPU: FastTD3's (Seo et al., 2025) architecture and batch, with
# the FastSAC authors' temperature (learned from 0.001 toward -dim(A)).
#   python -m rl_zoo3.train --algo fastsac --env <id> -conf sb3_fasttd3.hyperparams.fastsac_gpu --device cuda
# Not measured yet (benchmarks/README.md, "GPU runs").

# MuJoCo Playground humanoids: 1024 envs, gamma 0.97, support +-10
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

# EnvPool humanoids simulated on the GPU machine's CPU cores
envpool/Humanoid-v5:
  n_timesteps: !!float 1e7
  policy: 'MlpPolicy'
  n_envs: 128
  batch_size: 32768
  v_min: -250.0
  v_max: 1000.0
  compile: 'reduce-overhead'
