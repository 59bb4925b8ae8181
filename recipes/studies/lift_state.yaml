# What each kind of data buys on Lift, in state space, on a 2-core CPU (docs/training.md, "Studies").
# The paper's protocol: 3 expert demos (the first by id), 100 action-free demos, failed rollouts
# as suboptimal data, 3 held-out demos for the planner/IDM errors. 6 variants x 2 training seeds,
# each evaluated on the same 50 env seeds (100000-100049, which no stored episode was recorded
# from) with DDPM-100 and two DDIM-10 samplers.
#   ldp-data study recipes/studies/lift_state.yaml            # builds the store if it is missing
#   ldp-data study recipes/studies/lift_state.yaml --quick    # smoke test
# Results: docs/results/lift-state-study-skip.md (with the planner input skip the state recipes
# now have: LDP + Action-Free + Subopt 89/100 vs DP 59/100 with DDPM-100).
name: lift-state
store: ../stores/lift_state.zarr
build:
  env: Lift
  horizon: 150
  workers: 2
  parts:
    - {name: experts, policy: scripted, keep: successes, count: 103, seed: 0}
    - {name: failures, policy: scripted-noisy, keep: failures, count: 200, seed: 10000}
    - {name: experts-val, policy: scripted, keep: successes, count: 5, seed: 500}
split: {name: study, expert: 3, action_free: 100, suboptimal: 200, val: 3, pick: first, strip_action_free: true}
variants:
  - {name: dp, recipe: ../lift/state/dp.yaml}
  - {name: ldp, recipe: ../lift/state/ldp.yaml}
  - {name: ldp_actionfree, recipe: ../lift/state/ldp_actionfree.yaml}
  - {name: ldp_subopt, recipe: ../lift/state/ldp_subopt.yaml}
  - {name: ldp_actionfree_subopt, recipe: ../lift/state/ldp_actionfree_subopt.yaml}
  # "labelled by score" beside "labelled by success" (ldp_subopt): the IDM's optimal half is the
  # top half of its 203 action-labelled episodes (3 experts + 200 failures) by score.mi, the rest
  # its suboptimal half; the planner still trains on the success-labelled experts + action-free.
  - {name: ldp_subopt_mi, recipe: ../lift/state/ldp_subopt.yaml,
     sets: {idm.optimal_from: {score: mi, rule: top-half}}}
seeds: [1, 2]
scores:
  - {method: mi, where: "has_actions=true"}
eval:
  env: Lift
  episodes: 50
  seed: 100000
  horizon: 150
  parallel: 50
  samplers:
    - {sampler: ddpm}
    - {sampler: ddim, steps: 10, eta: 1.0}
    - {sampler: ddim, steps: 10, eta: 0.0}
out: ../../runs/study-lift-state
