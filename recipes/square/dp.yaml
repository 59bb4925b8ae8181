# Diffusion Policy baseline: actions diffused from image features + proprio, expert demos only.
extends: _base.yaml
name: square-dp
method: dp
planner:
  where: "optimal=true and has_actions=true"
  parts: [expert]
idm:
  where: "has_actions=true"
  parts: [expert]
  optimal_fraction: 1.0
horizons: {window: 17, action: 8}
