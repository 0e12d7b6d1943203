"""Checkpoint files: reading, the kind registry, strict weight loading, the inference export.

Kinds:
- `training`: a Lightning checkpoint written by `flows fit` (optimizer state, loops, callbacks,
  `hyper_parameters` = FlowsModule arguments, `flows.config` = resolved run config).
- `inference`: written by `export_inference_checkpoint` (EMA weights as the model's weights,
  resolved config, normalisation statistics, schema versions; no optimizer).
- `ensemble`: written by `flows ensemble` (`flows.ensemble.io`).
Each kind is registered by the package that defines its module (`flows.module`: training and
inference; `flows.ensemble`: ensemble) with `register_kind`; `flows.evaluation.load_predictor`
loads every kind.

Checkpoints are trusted local files (like Lightning's own loading, `torch.load(weights_only=False)`).
"""
