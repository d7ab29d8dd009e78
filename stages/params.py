"""params.yaml -> the mapping of stage sections (`pipeline.config` turns a section into its dataclass)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline import config
from pipeline.errors import ConfigError

DEFAULT_PARAMS = Path("params.yaml")


def read_params(path: Path | None) -> dict[str, Any]:
    """The whole params file as a dict; a missing default file means all defaults."""
    if path is None:
        if not DEFAULT_PARAMS.exists():
            return {}
        path = DEFAULT_PARAMS
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot read params ({' '.join(str(err).split())})") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: params must be a mapping of stage -> values")
    return data


def section_values(path: Path | None, name: str) -> dict[str, Any]:
    """Section `name` of the params file as a plain mapping (empty when absent)."""
    values = read_params(path).get(name)
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"params {name}: expected a mapping, got {values!r}")
    return values


def load_section(path: Path | None, name: str, **overrides: Any) -> Any:
    """Section `name` of the params file as its dataclass, command-line overrides applied first."""
    return config.section(name, section_values(path, name), **overrides)


def parse_topic_overrides(items: list[str]) -> dict[str, str]:
    """`--topic mid360=/livox/lidar` (repeatable) -> {"mid360": "/livox/lidar"}."""
    out = {}
    for item in items:
        modality, sep, topic = item.partition("=")
        if not sep or not modality or not topic:
            raise ConfigError(f"--topic {item!r}: expected MODALITY=TOPIC, e.g. mid360=/livox/lidar")
        out[modality.strip()] = topic.strip()
    return out
