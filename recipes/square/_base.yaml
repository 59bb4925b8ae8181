# square: what every LDP recipe for this task shares (paper settings, ldp-method.md §3, §10).
# The store must hold the split 'paper', e.g.:
#   ldp-data split STORE --name paper --expert 100 --action-free 100 --suboptimal 500 --val-count 10 --strip-action-free
task: NutAssemblySquare
store: stores/square.zarr
split: paper
data:
  image_key: obs/agentview_image
  proprio_keys: [obs/robot0_eef_pos, obs/robot0_eef_quat, obs/robot0_gripper_qpos]
  image_size: 64
vae:
  where: ""
  parts: [expert, action_free, suboptimal]
horizons: {window: 9, action: 4}
normalization: {widen: 0.1, action: clip}
model:
  size: paper
  vae_beta: 1e-6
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
  env: NutAssemblySquare
  episodes: 50
  horizon: 400
  sampler: ddim
  ddim_steps: 10
