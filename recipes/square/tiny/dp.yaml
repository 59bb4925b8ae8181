# Tiny preset of square/dp.
extends: [../dp.yaml, ../../tiny.yaml]
name: square-dp-tiny
horizons: {window: 17, action: 8}
