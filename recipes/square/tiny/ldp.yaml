# Tiny preset of square/ldp: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp.yaml, ../../tiny.yaml]
name: square-ldp-tiny
