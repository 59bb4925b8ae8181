# State-space preset of lift/dp: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
extends: [../dp.yaml, ../../state.yaml]
name: lift-dp-state
store: ../../stores/lift_state.zarr
eval:
  horizon: 150
