# Tiny preset of can/ldp_actionfree_subopt: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp_actionfree_subopt.yaml, ../../tiny.yaml]
name: can-ldp-actionfree-subopt-tiny
