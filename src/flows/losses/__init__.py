"""FlowS losses."""
