# The Lift state study with failures the paper's way (ldp-method.md §11/§14): the suboptimal data
# are the failed rollouts of a Diffusion Policy trained for only 1,000 steps on the 3 experts,
# instead of the scripted-noisy expert's failures of lift_state.yaml. Everything else is that
# study's: the same 103 + 5 scripted experts (seeds 0 and 500), 3 experts first by id, 100
# action-free, 200 failures, 3 val, the same training seeds and the same 50 eval env seeds.
# Only the variants that read failures differ from lift_state.yaml, so it is run with
#   ldp-data study recipes/studies/lift_state_shortdp.yaml --cells ldp_subopt,ldp_actionfree_subopt
# Results: docs/results/lift-state-study-shortdp.md.
name: lift-state-shortdp
store: ../stores/lift_state_shortdp.zarr
build:
  env: Lift
  horizon: 150
  workers: 2
  parts:
    - {name: experts, policy: scripted, keep: successes, count: 103, seed: 0}
    - {name: experts-val, policy: scripted, keep: successes, count: 5, seed: 500}
  short_dp: {recipe: ../lift/state/dp.yaml, steps: 1000, count: 200, seed: 20000}
split: {name: study, expert: 3, action_free: 100, suboptimal: 200, val: 3, pick: first, strip_action_free: true}
variants:
  - {name: dp, recipe: ../lift/state/dp.yaml}
  - {name: ldp, recipe: ../lift/state/ldp.yaml}
  - {name: ldp_actionfree, recipe: ../lift/state/ldp_actionfree.yaml}
  - {name: ldp_subopt, recipe: ../lift/state/ldp_subopt.yaml}
  - {name: ldp_actionfree_subopt, recipe: ../lift/state/ldp_actionfree_subopt.yaml}
seeds: [1, 2]
eval:
  env: Lift
  episodes: 50
  seed: 100000
  horizon: 150
  parallel: 50
  samplers:
    - {sampler: ddpm}
    - {sampler: ddim, steps: 10, eta: 1.0}
out: ../../runs/study-lift-state-shortdp
