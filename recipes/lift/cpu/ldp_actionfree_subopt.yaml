# LDP + Action-Free + Subopt on 64x64 agentview images, sized to train on a 2-core CPU
# (docs/training.md, "The CPU image recipe, measured"): the tiny VAE of recipes/tiny.yaml trained
# 2,500 steps, then the state recipes' planner (U-Net [32, 64, 128] with the full-resolution
# skip) and IDM (3 x 256) for 4,000 joint steps. Eval: DDIM-10 at eta 1, 150-step episodes.
# Measured (docs/training.md, "The CPU image recipe, measured"): 66 min of training on the
# shared 2-core CPU, 0/20 on Lift; the planner does not yet beat the repeat-state baseline
# (issue 19), while the state-space twin on the same data succeeds 16/20.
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
