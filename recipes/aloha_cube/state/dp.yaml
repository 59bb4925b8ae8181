# State-space preset of aloha_cube/dp: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# The generator records no cube pose stream, so the state is the 14-d joint position alone (obs/qpos):
# the policy does not observe where the cube is (docs/aloha.md, "Closed-loop evaluation").
extends: [../dp.yaml, ../../state.yaml]
name: aloha_cube-dp-state
store: ../../stores/aloha_cube_state.zarr
data:
  proprio_keys: [obs/qpos]
