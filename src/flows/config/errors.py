"""The one error type of config loading: says which file or override, which key, and what was expected."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config that cannot be composed or does not fit the schema."""
