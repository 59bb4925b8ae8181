# Tiny preset of aloha_cube/dp.
extends: [../dp.yaml, ../../tiny.yaml]
name: aloha_cube-dp-tiny
horizons: {window: 17, action: 8}
