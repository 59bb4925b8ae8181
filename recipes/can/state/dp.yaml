# State-space preset of can/dp: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# Not yet measured closed loop (the Lift state study is: docs/results/lift-state-study.md).
extends: [../dp.yaml, ../../state.yaml]
name: can-dp-state
store: ../../stores/can_state.zarr
