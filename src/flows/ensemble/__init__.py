"""Ensembles of trained FlowS models: one file, pooled candidates, NMS or endpoint clustering."""
