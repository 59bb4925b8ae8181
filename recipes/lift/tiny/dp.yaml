# Tiny preset of lift/dp.
extends: [../dp.yaml, ../../tiny.yaml]
name: lift-dp-tiny
horizons: {window: 17, action: 8}
