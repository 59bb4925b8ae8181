# State-space preset of aloha_cube/ldp_actionfree: same data routing, low-dim observations, CPU-sized (recipes/state.yaml).
# The generator records no cube pose stream, so the state is the 14-d joint position alone (obs/qpos):
# the policy does not observe where the cube is (docs/aloha.md, "Closed-loop evaluation").
extends: [../ldp_actionfree.yaml, ../../state.yaml]
name: aloha_cube-ldp-actionfree-state
store: ../../stores/aloha_cube_state.zarr
data:
  proprio_keys: [obs/qpos]
