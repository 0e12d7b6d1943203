"""FlowS model."""
