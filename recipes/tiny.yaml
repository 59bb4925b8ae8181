# Overrides that turn a paper recipe into its CPU-sized twin (merged last by each tiny preset).
model:
  size: tiny
  planner_down_dims: null
  # the tiny U-Net's top level (32 channels) is too narrow to pass 25-30 observation values
  # through: both skips (docs/training.md, "The CPU image recipe, measured")
  planner_full_res_skip: true
  planner_input_skip: true
  vae_channels: [16, 32, 32, 32, 32, 32]
  vae_norm_groups: 8
train:
  vae_steps: 300
  vae_batch_size: 16
  steps: 1000
  batch_size: 64
  idm_batch_size: 256
  lr: 3.0e-4
  warmup_steps: 50
  log_every: 10
  checkpoint_every: 250
eval:
  episodes: 20
  horizon: 200
