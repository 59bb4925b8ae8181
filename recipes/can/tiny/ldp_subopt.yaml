# Tiny preset of can/ldp_subopt: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp_subopt.yaml, ../../tiny.yaml]
name: can-ldp-subopt-tiny
