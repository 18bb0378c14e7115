# FastTD3 with SimbaV2 networks at paper scale, one GPU: the FastTD3 reference's recommended recipe
# (batch 8192, critic 512 wide x 2 blocks, actor 256 wide x 1 block, learning rate 3e-4 decayed by a
# cosine to 3e-5, no weight decay) on the tasks and settings of fasttd3_gpu.yml.
#   python -m rl_zoo3.train --algo fasttd3 --env <id> -conf sb3_fasttd3.hyperparams.fasttd3_simbav2_gpu --device cuda
# Not measured yet (benchmarks/README.md, "GPU runs"). Unlike the reference, the weight matrices are projected back onto
# the unit sphere after every optimiser step (as the SimbaV2 paper prescribes).

playground/T1JoystickFlatTerrain: &playground-gpu
  n_timesteps: !!float 1e8
  policy: 'SimbaV2MultiInputPolicy'
  n_envs: 1024
  batch_size: 8192
  learning_rate: !!float 3e-4
  gamma: 0.97
  v_min: -10.0
  v_max: 10.0
  compile: 'reduce-overhead'
  policy_kwargs: &recipe "dict(net_arch=dict(pi=[256], qf=[512, 512]), learning_rate_end=3e-5, optimizer_kwargs=dict(weight_decay=0.0))"

playground/T1JoystickRoughTerrain:
  <<: *playground-gpu

playground/G1JoystickFlatTerrain:
  <<: *playground-gpu

playground/G1JoystickRoughTerrain:
  <<: *playground-gpu

playground/CheetahRun:
  <<: *playground-gpu
  policy: 'SimbaV2Policy'
  gamma: 0.99
  n_steps: 3
  v_min: -500.0
  v_max: 500.0
  std_min: 0.1
  target_policy_noise: 0.1

envpool/Humanoid-v5: &envpool-gpu
  n_timesteps: !!float 1e7
  policy: 'SimbaV2Policy'
  n_envs: 128
  batch_size: 8192
  learning_rate: !!float 3e-4
  v_min: -250.0
  v_max: 1000.0
  compile: 'reduce-overhead'
  policy_kwargs: *recipe

envpool/T1JoystickFlatTerrain-v1:
  <<: *envpool-gpu
  policy: 'SimbaV2MultiInputPolicy'
  gamma: 0.97
  v_min: -10.0
  v_max: 10.0
