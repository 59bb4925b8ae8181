# State-space preset of can/ldp_actionfree: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# Not yet measured closed loop (the Lift state study is: docs/results/lift-state-study.md).
extends: [../ldp_actionfree.yaml, ../../state.yaml]
name: can-ldp-actionfree-state
store: ../../stores/can_state.zarr
