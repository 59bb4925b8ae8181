# Tiny preset of can/ldp: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp.yaml, ../../tiny.yaml]
name: can-ldp-tiny
