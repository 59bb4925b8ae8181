# State-space preset of lift/ldp_actionfree: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
extends: [../ldp_actionfree.yaml, ../../state.yaml]
name: lift-ldp-actionfree-state
store: ../../stores/lift_state.zarr
eval:
  horizon: 150
