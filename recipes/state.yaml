# Overrides that turn a paper recipe into its state-space, CPU-sized twin (merged last by each
# recipes/<task>/state/<variant>.yaml). No camera and no VAE: the planner diffuses the normalised
# low-dim observation vector (end-effector pose, gripper, object state), the IDM maps pairs of it
# to actions and the DP baseline conditions on the same vector.
#
# Sizes chosen for a 2-core CPU (docs/training.md, "State-space recipes"): a 1-D U-Net planner of
# ~1.1 M parameters ([32, 64, 128]) instead of the paper's 65.6 M, a 3-block IDM of width 256,
# 2,000 joint steps at lr 1e-3 with a 100-step warm-up. The planner has the full-resolution skip and
# the linear input skip (19 values do not pass through 32 channels: docs/training.md, issue 19). Eval samples with DDPM-100: in the Lift
# state study DDIM-10 at eta 1 matched it for DP, LDP+Subopt and LDP+Action-Free+Subopt but fell
# outside its 95 % interval for LDP and LDP+Action-Free, and eta 0 for all but LDP+Action-Free
# (docs/training.md, "Samplers"). Pass --sampler ddim --eta 1 to eval for a 10x cheaper check.
data:
  image_key: null
  proprio_keys: [obs/robot0_eef_pos, obs/robot0_eef_quat, obs/robot0_gripper_qpos, obs/object]
vae:
  where: ""
  parts: null
model:
  size: tiny
  planner_down_dims: [32, 64, 128]
  planner_full_res_skip: true
  planner_input_skip: true
  idm_blocks: 3
  idm_hidden_dim: 256
train:
  steps: 2000
  batch_size: 128
  idm_batch_size: 512
  lr: 1.0e-3
  warmup_steps: 100
  log_every: 50
  checkpoint_every: 500
eval:
  episodes: 50
  sampler: ddpm
  ddim_steps: 10
  ddim_eta: 1.0
