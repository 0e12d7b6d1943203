"""FlowS metrics."""
