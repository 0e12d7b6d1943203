"""Predictions files (npz) and WOMD challenge submissions."""
