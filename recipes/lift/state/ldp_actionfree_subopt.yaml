# State-space preset of lift/ldp_actionfree_subopt: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
extends: [../ldp_actionfree_subopt.yaml, ../../state.yaml]
name: lift-ldp-actionfree-subopt-state
store: ../../stores/lift_state.zarr
eval:
  horizon: 150
