# Tiny preset of aloha_cube/ldp: same data routing, CPU-sized models and steps (minutes on 2 cores).
extends: [../ldp.yaml, ../../tiny.yaml]
name: aloha_cube-ldp-tiny
