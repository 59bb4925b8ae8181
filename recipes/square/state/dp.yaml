# State-space preset of square/dp: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# Not yet measured closed loop (the Lift state study is: docs/results/lift-state-study.md).
extends: [../dp.yaml, ../../state.yaml]
name: square-dp-state
store: ../../stores/square_state.zarr
