"""FlowS data."""
