# State-space preset of lift/ldp_subopt: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
extends: [../ldp_subopt.yaml, ../../state.yaml]
name: lift-ldp-subopt-state
store: ../../stores/lift_state.zarr
eval:
  horizon: 150
