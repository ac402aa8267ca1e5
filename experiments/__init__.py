"""Experiment presets (configs only, no library code): ``experiments.presets.PRESETS``."""
