# LDP + Action-Free + Subopt: planner on expert + action-free demos, IDM on expert + failed rollouts (50/50).
extends: _base.yaml
name: square-ldp-actionfree-subopt
planner:
  where: "optimal=true"
  parts: [expert, action_free]
idm:
  where: "has_actions=true"
  parts: [expert, suboptimal]
  optimal_fraction: 0.5
  mix: exact
