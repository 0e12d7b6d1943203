"""Compose a config from `configs/`: a `defaults` list of group choices, `_self_`, then dotlist overrides.

A config file may start with

    defaults:
      - data: womd          # merges configs/data/womd.yaml
      - model: flows
      - trainer: default
      - _self_              # this file's own keys (implicitly last when omitted)

Group files are merged at the top level (each holds its own top-level sections, e.g. `data/womd.yaml`
holds `data: {...}`; `model/*.yaml` holds `model`, `loss`, `optim`, `inference`). A group file may
itself have a defaults list (an experiment builds on another one). On the command line,
`group=option` (no dot, a group directory under the config root) swaps that group's choice and
`a.b.c=value` overrides a key. The result is checked against `flows.config.schema`.
"""

from __future__ import annotations

import difflib
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import (
    ConfigKeyError,
    InterpolationResolutionError,
    OmegaConfBaseException,
    ValidationError,
)

from flows.config.checks import check_values
from flows.config.errors import ConfigError
from flows.config.schema import build_schema
from flows.io.atomic import atomic_write_text

GROUP_MARKERS = ("data", "model", "trainer", "callbacks", "logger", "experiment")
REFERENCE_MODEL = "flows"
TIMESTAMP_ENV = "FLOWS_RUN_TIMESTAMP"


def _now(fmt: str = "%Y%m%d-%H%M%S") -> str:
    # One timestamp per launch: DDP workers re-run the command and inherit the environment, so
    # every rank resolves `${now:...}` to the same run directory.
    stamp = os.environ.get(TIMESTAMP_ENV)
    if stamp is None:
        stamp = str(time.time())
        os.environ[TIMESTAMP_ENV] = stamp
    return time.strftime(fmt, time.localtime(float(stamp)))


if not OmegaConf.has_resolver("now"):
    _register = getattr(OmegaConf, "register_resolver", None) or OmegaConf.register_new_resolver
    _register("now", _now)


@dataclass
class _Source:
    """One piece of the composition, in merge order."""

    name: str  # file path or "override 'k=v'"
    content: dict[str, Any]


def find_config_root(config_path: Path) -> Path:
    """The nearest directory at or above the config file that holds config groups (`trainer/`, `model/` ...)."""
    env = os.environ.get("FLOWS_CONFIG_ROOT")
    if env:
        return Path(env)
    for directory in [config_path.parent, *config_path.parent.parents]:
        if any((directory / g).is_dir() for g in GROUP_MARKERS if g != "experiment"):
            return directory
    raise ConfigError(f"{config_path}: no config root found (a directory with data/, model/, trainer/ ... above it)")


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        with open(path) as f:
            content = yaml.safe_load(f)
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e}") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from e
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(content).__name__}")
    return content


def _group_options(root: Path, group: str) -> list[str]:
    return sorted(p.stem for p in (root / group).glob("*.yaml")) if (root / group).is_dir() else []


def _group_file(root: Path, group: str, option: str, where: str) -> Path:
    path = root / group / f"{option}.yaml"
    if not path.is_file():
        options = _group_options(root, group)
        if not options:
            raise ConfigError(f"{where}: unknown config group '{group}' (no directory {root / group})")
        raise ConfigError(f"{where}: '{group}: {option}' not found; options in {root / group}: {', '.join(options)}")
    return path


def _compose_file(
    path: Path, root: Path, choices: dict[str, str | None], stack: tuple[Path, ...], used: dict[str, str | None]
) -> list[_Source]:
    path = path.resolve()
    if path in stack:
        chain = " -> ".join(str(p) for p in (*stack, path))
        raise ConfigError(f"defaults cycle: {chain}")
    content = _read_yaml(path)
    defaults = content.pop("defaults", [])
    if not isinstance(defaults, list):
        raise ConfigError(f"{path}: 'defaults' must be a list, got {type(defaults).__name__}")
    entries: list[Any] = list(defaults)
    if "_self_" not in entries:
        entries.append("_self_")
    sources: list[_Source] = []
    for entry in entries:
        if entry == "_self_":
            sources.append(_Source(str(path), content))
            continue
        if not (isinstance(entry, dict) and len(entry) == 1):
            raise ConfigError(f"{path}: defaults entry {entry!r}: expected '_self_' or a one-key mapping 'group: option'")
        (group, option), = entry.items()
        where = str(path)
        if group in choices:
            option = choices[group]
            where = f"override '{group}={option}'"
        used[group] = option
        if option is None:
            continue
        sub = _group_file(root, group, str(option), where=where)
        # inside the chosen file, its own `group: ...` entries are not the override's target
        inner = {g: o for g, o in choices.items() if g != group}
        sources.extend(_compose_file(sub, root, inner, (*stack, path), used))
    return sources


def _split_overrides(overrides: Iterable[str], root: Path) -> tuple[dict[str, str | None], list[str]]:
    groups: dict[str, str | None] = {}
    dotlist: list[str] = []
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected key=value (e.g. trainer.max_steps=100)")
        key, value = item.split("=", 1)
        if key.startswith("+") or key.startswith("~"):
            raise ConfigError(f"override '{item}': '+'/'~' prefixes are not supported; keys must exist in the schema")
        if "." not in key and (root / key).is_dir():
            groups[key] = None if value in ("null", "none", "") else value
        else:
            dotlist.append(item)
    return groups, dotlist


def _node_keys(node: Any) -> list[str]:
    if isinstance(node, DictConfig):
        return [str(k) for k in node.keys()]
    return []


def explain_error(e: OmegaConfBaseException, cfg: DictConfig, source: str) -> ConfigError:
    full_key = getattr(e, "full_key", None) or ""
    if isinstance(e, ConfigKeyError) or "not in" in str(e) or "Key '" in str(e) and "not" in str(e):
        parts = full_key.split(".") if full_key else []
        parent_path = ".".join(parts[:-1])
        bad = parts[-1] if parts else getattr(e, "key", "?")
        parent = OmegaConf.select(cfg, parent_path) if parent_path else cfg
        valid = _node_keys(parent)
        close = difflib.get_close_matches(str(bad), valid, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        level = parent_path or "<top level>"
        return ConfigError(
            f"{source}: unknown key '{full_key or bad}'{hint}; valid keys at '{level}': {', '.join(valid) or '(none)'}"
        )
    if isinstance(e, ValidationError):
        first = str(e).splitlines()[0]
        return ConfigError(f"{source}: wrong type for key '{full_key}': {first}")
    return ConfigError(f"{source}: {type(e).__name__}: {str(e).splitlines()[0]} (key '{full_key}')")


def _reference_model(root: Path, used: dict[str, str | None]) -> dict[str, Any] | None:
    ref = root / "model" / f"{REFERENCE_MODEL}.yaml"
    if not ref.is_file():
        chosen = used.get("model")
        if not chosen:
            return None
        ref = root / "model" / f"{chosen}.yaml"
    content = _read_yaml(ref)
    content.pop("defaults", None)
    return content


def load_config(config_path: str | os.PathLike, overrides: Sequence[str] = ()) -> DictConfig:
    """Compose `config_path` with its defaults and `overrides`, check it against the schema, resolve it."""
    cfg = resolve(compose_config(config_path, overrides))
    check_values(cfg)
    return cfg


def run_dir_is_per_launch(cfg: DictConfig) -> bool:
    """Whether an unresolved config's `run.dir` names a new directory each launch (holds `${now:...}`)."""
    raw = OmegaConf.to_container(cfg.run, resolve=False).get("dir")  # type: ignore[union-attr]
    return isinstance(raw, str) and "${now:" in raw


def compose_config(config_path: str | os.PathLike, overrides: Sequence[str] = ()) -> DictConfig:
    """`load_config` before resolving and the value checks (for `run_dir_is_per_launch`)."""
    path = Path(config_path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    root = find_config_root(path.resolve())
    choices, dotlist = _split_overrides(overrides, root)
    used: dict[str, str | None] = {}
    sources = _compose_file(path, root, choices, (), used)
    unused = sorted(set(choices) - set(used))
    if unused:
        raise ConfigError(
            f"override of group(s) {', '.join(unused)}: not in the defaults list of {path} "
            f"(its groups: {', '.join(sorted(used)) or 'none'})"
        )
    schema = build_schema(_reference_model(root, used))
    cfg = OmegaConf.structured(schema)
    # merged in place: OmegaConf.merge deep-copies the whole config per source, which was most of the
    # time a config error takes to report (a failed merge raises; the config is not used after it)
    for src in sources:
        try:
            cfg.merge_with(OmegaConf.create(src.content))
        except OmegaConfBaseException as e:
            raise explain_error(e, cfg, src.name) from e
    for item in dotlist:
        try:
            cfg.merge_with(OmegaConf.from_dotlist([item]))
        except OmegaConfBaseException as e:
            raise explain_error(e, cfg, f"override '{item}'") from e
    return cfg


def resolve(cfg: DictConfig) -> DictConfig:
    """Resolve every interpolation in place (the timestamp of `${now:}` is fixed from here on)."""
    try:
        OmegaConf.resolve(cfg)
    except (InterpolationResolutionError, ValidationError) as e:
        raise ConfigError(f"cannot resolve key '{getattr(e, 'full_key', '?')}': {str(e).splitlines()[0]}") from e
    return cfg


def config_from_dict(content: dict[str, Any]) -> DictConfig:
    """A resolved plain dict (from a checkpoint or config.yaml) back into a schema-checked config."""
    schema = build_schema({k: content.get(k) for k in ("model", "loss", "optim", "inference")})
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.create(content))
    except OmegaConfBaseException as e:
        base = OmegaConf.structured(schema)
        raise explain_error(e, base, "stored config") from e


def to_dict(cfg: DictConfig) -> dict[str, Any]:
    """Plain, resolved container of `cfg` (what goes into config.yaml and checkpoints)."""
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def save_config(cfg: DictConfig, path: str | os.PathLike) -> Path:
    """Write the resolved config as YAML, atomically (temp name in the same directory, then rename)."""
    path = Path(path)
    atomic_write_text(path, OmegaConf.to_yaml(cfg, resolve=True))
    return path
