# aloha_cube: what every LDP recipe for this task shares (paper settings, ldp-method.md §3, §10).
# The store must hold the split 'paper', e.g.:
#   ldp-data split STORE --name paper --expert 25 --action-free 25 --suboptimal 500 --val-count 10 --strip-action-free
task: aloha-transfer-cube
store: stores/aloha_cube.zarr
split: paper
data:
  image_key: obs/right_wrist_image
  proprio_keys: [obs/qpos]
  image_size: 64
vae:
  where: ""
  parts: [expert, action_free, suboptimal]
horizons: {window: 9, action: 4}
normalization: {widen: 0.1, action: minmax}
model:
  size: paper
  vae_beta: 1e-7
  planner_down_dims: [512, 1024, 2048]
train:
  seed: 1
  vae_steps: 300000
  vae_batch_size: 128
  steps: 500000
  batch_size: 256
  idm_batch_size: 2048
  lr: 1.0e-4
  warmup_steps: 1000
  checkpoint_every: 100000
eval:
  env: aloha-transfer-cube
  # env seed s = the cube pose of generator episode s (generator --seed 0); start far past any
  # generated range so no training episode's cube pose is evaluated
  seed: 100000
  episodes: 50
  horizon: 400
  sampler: ddim
  ddim_steps: 10
