"""FlowS callbacks."""
