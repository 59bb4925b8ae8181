# LDP + Subopt: the IDM also learns from failed rollouts, 50/50 with expert transitions in every batch.
extends: _base.yaml
name: aloha_cube-ldp-subopt
planner:
  where: "optimal=true"
  parts: [expert]
idm:
  where: "has_actions=true"
  parts: [expert, suboptimal]
  optimal_fraction: 0.5
  mix: exact
