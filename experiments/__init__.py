"""Experiment scripts (tables, baselines); the run presets are ``jaxsafe.presets``."""
