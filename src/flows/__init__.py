"""FlowS: one-step generative motion prediction via local transport conditioning."""

__version__ = "0.1.0"
