# Tiny preset of can/dp.
extends: [../dp.yaml, ../../tiny.yaml]
name: can-dp-tiny
horizons: {window: 17, action: 8}
