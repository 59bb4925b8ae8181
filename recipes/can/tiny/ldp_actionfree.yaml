# Tiny preset of can/ldp_actionfree: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp_actionfree.yaml, ../../tiny.yaml]
name: can-ldp-actionfree-tiny
