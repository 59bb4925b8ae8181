# What each kind of data buys on PickPlaceCan, in state space (the Lift study's protocol with
# 10 expert demos, so that DP does not saturate; docs/training.md, "Studies"). Not yet run: the
# store alone is ~80,000 simulated steps (the scripted Can expert takes ~260 steps, a failure
# the full 400), about 2.5 hours of one core at the ~9 steps/s measured on the shared 2-core CPU.
#   ldp-data study recipes/studies/can_state.yaml --check
#   ldp-data study recipes/studies/can_state.yaml --threads 1
name: can-state
store: ../stores/can_state.zarr
build:
  env: PickPlaceCan
  horizon: 400
  workers: 2
  parts:
    - {name: experts, policy: scripted, keep: successes, count: 110, seed: 0}
    - {name: failures, policy: scripted-noisy, keep: failures, count: 200, seed: 10000}
    - {name: experts-val, policy: scripted, keep: successes, count: 5, seed: 500}
split: {name: study, expert: 10, action_free: 100, suboptimal: 200, val: 3, pick: first, strip_action_free: true}
variants:
  - {name: dp, recipe: ../can/state/dp.yaml}
  - {name: ldp, recipe: ../can/state/ldp.yaml}
  - {name: ldp_actionfree, recipe: ../can/state/ldp_actionfree.yaml}
  - {name: ldp_subopt, recipe: ../can/state/ldp_subopt.yaml}
  - {name: ldp_actionfree_subopt, recipe: ../can/state/ldp_actionfree_subopt.yaml}
seeds: [1, 2]
eval:
  env: PickPlaceCan
  episodes: 50
  seed: 100000
  horizon: 400
  parallel: 50
  samplers:
    - {sampler: ddpm}
    - {sampler: ddim, steps: 10, eta: 1.0}
out: ../../runs/study-can-state
