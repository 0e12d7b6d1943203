"""The error every checkpoint reader raises."""

from __future__ import annotations


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (names the file and what is wrong)."""
