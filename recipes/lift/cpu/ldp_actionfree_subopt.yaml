# LDP + Action-Free + Subopt on 64x64 agentview images, sized to train on a 2-core CPU
# (docs/training.md, "An image recipe for the CPU"): the tiny VAE of recipes/tiny.yaml trained
# 2,500 steps, then the state recipes' planner (U-Net [32, 64, 128] with the full-resolution
# skip) and IDM (3 x 256) for 4,000 joint steps. Eval: DDIM-10 at eta 1, 150-step episodes.
# Not yet measured closed loop: its first run was stopped in the VAE stage (1.4 s per VAE step
# on a shared CPU) to leave the cores to the state study; see NOTES.md.
extends: [../ldp_actionfree_subopt.yaml, ../../tiny.yaml]
name: lift-ldp-actionfree-subopt-cpu
store: ../../stores/lift_img.zarr
model:
  planner_down_dims: [32, 64, 128]
  planner_full_res_skip: true
  idm_blocks: 3
  idm_hidden_dim: 256
train:
  vae_steps: 2500
  vae_batch_size: 32
  steps: 4000
  batch_size: 128
  idm_batch_size: 512
  lr: 5.0e-4
  warmup_steps: 100
  log_every: 50
  checkpoint_every: 500
eval:
  episodes: 20
  horizon: 150
  sampler: ddim
  ddim_steps: 10
  ddim_eta: 1.0
