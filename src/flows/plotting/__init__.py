"""Scene drawings (matplotlib, Agg backend)."""
