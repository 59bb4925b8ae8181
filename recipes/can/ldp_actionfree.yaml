# LDP + Action-Free: the planner also learns from action-free demos; the IDM from the experts only.
extends: _base.yaml
name: can-ldp-actionfree
planner:
  where: "optimal=true"
  parts: [expert, action_free]
idm:
  where: "has_actions=true"
  parts: [expert]
  optimal_fraction: 1.0
  mix: exact
