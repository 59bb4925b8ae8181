# LDP + Action-Free + Subopt on 64x64 agentview images, sized to train on a 2-core CPU
# (docs/training.md, "The CPU image recipe, measured"): the tiny VAE of recipes/tiny.yaml trained
# 2,500 steps, then a planner U-Net [64, 128, 256] with the full-resolution skip and the linear
# input skip, and the IDM (3 x 256), for 4,000 joint steps. Eval: DDIM-10 at eta 1, 150-step
# episodes from env seed 100000 (past every seed the store's rollouts were recorded from).
# Measured (issue 19): 18/20 on Lift (95 % CI 70-97 %), held-out planner forecast MSE 0.006 vs
# 0.038 for repeating the current state; the same recipe with the [32, 64, 128] planner and no
# input skip scored 0/20, its planner unable to copy its 25 noisy input values.
extends: [../ldp_actionfree_subopt.yaml, ../../tiny.yaml]
name: lift-ldp-actionfree-subopt-cpu
store: ../../stores/lift_img.zarr
model:
  planner_down_dims: [64, 128, 256]
  planner_full_res_skip: true
  planner_input_skip: true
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
  seed: 100000
  sampler: ddim
  ddim_steps: 10
  ddim_eta: 1.0
