# State-space preset of square/ldp_actionfree: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# Not yet measured closed loop (the Lift state study is: docs/results/lift-state-study.md).
extends: [../ldp_actionfree.yaml, ../../state.yaml]
name: square-ldp-actionfree-state
store: ../../stores/square_state.zarr
