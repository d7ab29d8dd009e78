"""params.yaml and pipeline/config.py say the same thing: params.yaml writes every value out (DVC
tracks its leaf keys, and a user reads it to see what can be set), config.py holds the defaults,
and a value that differs between them is one of the demo's deliberate choices listed here."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline import config, mapping

PARAMS = Path(__file__).resolve().parent.parent / "params.yaml"

# Leaf keys where the demo deliberately departs from the library's default, and why.
DEMO_CHOICES = {
    "extract.topics.mid360": "the demo names every topic (default: found by message type)",
    "extract.topics.avia": "the demo names every topic",
    "extract.topics.radar": "the demo names every topic",
    "extract.topics.gt": "the demo names every topic",
    "extract.workers": "two processes on the 2-core machine (default: one)",
    "synth.compression": "lz4 chunks: bz2's compression was 2/3 of synth's CPU at real density (default: MMAUD's bz2)",
    "cluster.splits.types": "the drone-type split of the demo's world (default: none)",
    "cluster.splits.val": "the demo's validation flights (default: none)",
    "score.pools.paper_conditions": "the demo's rooftop M300 test flights, as the paper's test (default: no pool)",
}


def leaves(value: Any, prefix: str = "") -> dict[str, Any]:
    """{"a.b.c": value} for every leaf of nested mappings (an empty mapping has none)."""
    if not isinstance(value, dict):
        return {prefix.rstrip("."): value}
    out: dict[str, Any] = {}
    for key, inner in value.items():
        out.update(leaves(inner, f"{prefix}{key}."))
    return out


def departures_from_defaults(params: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Leaf key -> (params value, default) wherever a section of `params` departs from config.py."""
    out = {}
    for name, values in params.items():
        if name not in config.SECTIONS:
            continue  # `train`: the variants, each its own config (pipeline.config.train_variant)
        given = leaves(mapping.plain(config.section(name, values)), f"{name}.")
        default = leaves(mapping.plain(config.section(name, {})), f"{name}.")
        for key in sorted(given.keys() | default.keys()):
            if given.get(key) != default.get(key):
                out[key] = (given.get(key), default.get(key))
    return out


def test_params_yaml_departs_from_config_defaults_only_where_the_demo_chooses_to():
    departures = departures_from_defaults(yaml.safe_load(PARAMS.read_text()))
    assert {k: v for k, v in departures.items() if k not in DEMO_CHOICES} == {}
    assert sorted(departures) == sorted(DEMO_CHOICES)  # a choice that became the default leaves the list


def test_a_default_changed_in_one_place_only_is_caught():
    params = yaml.safe_load(PARAMS.read_text())
    params["score"]["kalman"]["gate_chi2"] = 9.21  # as if config.py's 11.34 had moved and params.yaml had not
    assert departures_from_defaults(params)["score.kalman.gate_chi2"] == (9.21, 11.34)
