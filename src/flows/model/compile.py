"""torch.compile of a FlowsModel's parts in place (inductor by default), for training (`trainer.compile`) and inference (`inference.compile`)."""

from __future__ import annotations

from torch import nn


def compile_model(model: nn.Module, backend: str = "inductor", dynamic: bool = True, mode: str | None = None) -> list[str]:
    """torch.compile every child of `model` that holds parameters, in place (state-dict keys unchanged) -> their names.

    `dynamic=True`: one graph serves every batch and scene size (no recompilation per padded
    shape). Under compilation the encoder runs its padded grid and the attention core one block
    (flows.model.encoder / local_attention check `torch.compiler.is_compiling()`), the same
    function as eager. `mode` is torch.compile's (e.g. "reduce-overhead": CUDA graphs, static shapes).
    """
    names = []
    for name, child in model.named_children():
        if isinstance(child, nn.Module) and any(True for _ in child.parameters()):
            child.compile(backend=backend, dynamic=dynamic, **({"mode": mode} if mode else {}))
            names.append(name)
    return names


def is_compiled(model: nn.Module) -> bool:
    """True when some child of `model` has been compiled by `compile_model`."""
    return any(getattr(child, "_compiled_call_impl", None) is not None for child in model.children())


__all__ = ["compile_model", "is_compiled"]
