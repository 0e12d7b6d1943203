"""Value checks of a composed config: settings that fit the schema's types but cannot work.

Each is refused when the config is loaded, naming the key and what was expected, instead of a
traceback (or a failure after a full epoch) deep inside the run.
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from flows.config.errors import ConfigError

# key: smallest allowed value
MINIMUM = {
    "data.batch_size": 1,
    "data.eval_batch_size": 1,
    "data.num_workers": 0,
    "data.max_agents": 1,
    "data.max_map": 1,
    "trainer.accumulate_grad_batches": 1,
    "model.prior.num_modes": 1,
    "model.prior.samples": 1,
    "model.nms.num_out": 1,
}
# key: allowed values (as a typed config holds them: `true` in a string field reads "True")
CHOICES = {
    "inference.compile_encoder": ("auto", "True", "False", "true", "false", True, False),
}


def _get(cfg: DictConfig, key: str) -> object:
    return OmegaConf.select(cfg, key, default=None)


def check_values(cfg: DictConfig) -> None:
    """Raise ConfigError for the first value that cannot work (keys absent from `cfg` are not checked)."""
    for key, low in MINIMUM.items():
        value = _get(cfg, key)
        if isinstance(value, int) and not isinstance(value, bool) and value < low:
            raise ConfigError(f"{key}={value}: expected an integer >= {low}")
    for key, allowed in CHOICES.items():
        value = _get(cfg, key)
        if value is not None and value not in allowed:
            raise ConfigError(f"{key}={value!r}: expected one of auto, true, false")
    modes, samples, num_out = (_get(cfg, k) for k in ("model.prior.num_modes", "model.prior.samples", "model.nms.num_out"))
    if all(isinstance(v, int) for v in (modes, samples, num_out)) and modes * samples < num_out:
        raise ConfigError(
            f"model.prior.num_modes={modes} x model.prior.samples={samples} = {modes * samples} candidates, "
            f"fewer than the model.nms.num_out={num_out} trajectories NMS keeps: raise num_modes or samples"
        )
