"""Tokens kept per scene (the paper's 128 agents and 768 map segments): the defaults of `data.max_agents / max_map`."""

from __future__ import annotations

MAX_AGENTS = 128
MAX_MAP = 768
