"""Synthetic WOMD-format scenes (the built-in demo data): `generate_scenarios`, `write_synth`."""

from data_prep.synth.generate import generate_scenarios, generate_scene, write_synth

__all__ = ["generate_scenarios", "generate_scene", "write_synth"]
