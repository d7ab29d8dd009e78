"""params.yaml -> typed stage params; command-line overrides applied on top."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import ConfigError

DEFAULT_PARAMS = Path("params.yaml")


def load_params(path: Path | None) -> dict[str, Any]:
    """The whole params file as a dict; a missing default file means all defaults."""
    if path is None:
        if not DEFAULT_PARAMS.exists():
            return {}
        path = DEFAULT_PARAMS
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"{path}: cannot read params ({err})") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: params must be a mapping of stage -> values")
    return data


def parse_topic_overrides(items: list[str]) -> dict[str, str]:
    """`--topic mid360=/livox/lidar` (repeatable) -> {"mid360": "/livox/lidar"}."""
    out = {}
    for item in items:
        modality, sep, topic = item.partition("=")
        if not sep or not modality or not topic:
            raise ConfigError(f"--topic {item!r}: expected MODALITY=TOPIC, e.g. mid360=/livox/lidar")
        out[modality.strip()] = topic.strip()
    return out
