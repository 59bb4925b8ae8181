# State-space preset of lift/ldp: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
extends: [../ldp.yaml, ../../state.yaml]
name: lift-ldp-state
store: ../../stores/lift_state.zarr
eval:
  horizon: 150
