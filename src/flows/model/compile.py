"""torch.compile of a FlowsModel's parts in place (inductor by default), for training (`trainer.compile`) and inference (`inference.compile`)."""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

COMPILE_ENCODER = ("auto", True, False)


def compile_model(model: nn.Module, backend: str = "inductor", dynamic: bool = True, mode: str | None = None,
                  skip: Iterable[str] = ()) -> list[str]:
    """torch.compile every child of `model` that holds parameters, except those named in `skip`, in place (state-dict
    keys unchanged) -> their names.

    `dynamic=True`: one graph serves every batch and scene size (no recompilation per padded
    shape). Under compilation the encoder runs its padded grid and the attention core one block
    (flows.model.encoder / local_attention check `torch.compiler.is_compiling()`), the same
    function as eager. `mode` is torch.compile's (e.g. "reduce-overhead": CUDA graphs, static shapes).
    """
    skip = set(skip)
    unknown = skip - {name for name, _ in model.named_children()}
    if unknown:
        raise ValueError(f"compile_model: no parts named {sorted(unknown)} (the model has "
                         f"{sorted(name for name, _ in model.named_children())})")
    names = []
    for name, child in model.named_children():
        if name not in skip and isinstance(child, nn.Module) and any(True for _ in child.parameters()):
            child.compile(backend=backend, dynamic=dynamic, **({"mode": mode} if mode else {}))
            names.append(name)
    return names


def inference_skip(model: nn.Module, compile_encoder: str | bool = "auto") -> tuple[str, ...]:
    """The parts `inference.compile` leaves eager -> ("encoder",) or ().

    `compile_encoder` "auto": the encoder stays eager when its parameters are on the CPU. There its
    eager inference packs the valid tokens and runs the C kernels, which a compiled graph cannot
    (data-dependent token count, opaque calls): the compiled padded grid was slower than eager
    (docs/decisions.md, "torch.compile for inference"), while the parts after it gain from the
    fused elementwise ops. On other devices every part is compiled. True / False force it.
    """
    if isinstance(compile_encoder, str) and compile_encoder.lower() in ("true", "false"):
        compile_encoder = compile_encoder.lower() == "true"  # a typed config holds `true` as the string "True"
    if compile_encoder not in COMPILE_ENCODER:
        raise ValueError(f"inference.compile_encoder: expected one of auto, true, false, got {compile_encoder!r}")
    encoder = getattr(model, "encoder", None)
    if encoder is None:
        return ()
    if compile_encoder == "auto":
        first = next(encoder.parameters(), None)
        return ("encoder",) if first is not None and first.device.type == "cpu" else ()
    return () if compile_encoder else ("encoder",)


def is_compiled(model: nn.Module) -> bool:
    """True when some child of `model` has been compiled by `compile_model`."""
    return any(getattr(child, "_compiled_call_impl", None) is not None for child in model.children())


__all__ = ["COMPILE_ENCODER", "compile_model", "inference_skip", "is_compiled"]
