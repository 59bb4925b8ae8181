# LDP: planner and IDM on the expert demos only.
extends: _base.yaml
name: square-ldp
planner:
  where: "optimal=true"
  parts: [expert]
idm:
  where: "has_actions=true"
  parts: [expert]
  optimal_fraction: 1.0
  mix: exact
