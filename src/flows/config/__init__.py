"""Config loading (defaults-list composition, dotlist overrides) and the typed schema."""

from flows.config.compose import config_from_dict, load_config, save_config, to_dict
from flows.config.errors import ConfigError
from flows.config.schema import SCHEMA_VERSION

__all__ = ["ConfigError", "SCHEMA_VERSION", "config_from_dict", "load_config", "save_config", "to_dict"]
