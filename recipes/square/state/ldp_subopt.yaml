# State-space preset of square/ldp_subopt: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# Not yet measured closed loop (the Lift state study is: docs/results/lift-state-study.md).
extends: [../ldp_subopt.yaml, ../../state.yaml]
name: square-ldp-subopt-state
store: ../../stores/square_state.zarr
