"""Generators of small, realistic test data (robomimic-format files, synthetic scenes)."""
