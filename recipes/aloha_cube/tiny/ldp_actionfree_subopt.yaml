# Tiny preset of aloha_cube/ldp_actionfree_subopt: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp_actionfree_subopt.yaml, ../../tiny.yaml]
name: aloha_cube-ldp-actionfree-subopt-tiny
