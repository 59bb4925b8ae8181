# Tiny preset of aloha_cube/ldp_actionfree: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp_actionfree.yaml, ../../tiny.yaml]
name: aloha_cube-ldp-actionfree-tiny
