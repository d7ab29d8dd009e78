"""params.yaml is checked: unknown keys at any depth and wrong types are one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from pipeline import config
from pipeline.config import ClusterParams, ConfigError, Loss, OnBadMessage, ScoreParams, train_variant
from pipeline.errors import FormatError
from pipeline.records import ShardManifest
from stages.cli import app

REPO = Path(__file__).resolve().parents[1]


def test_the_projects_params_file_loads_every_section():
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for name in config.SECTIONS:
        config.section(name, params.get(name))
    for variant in params["train"]["variants"]:
        assert train_variant(params["train"], variant).name == variant


@pytest.mark.parametrize(("section", "values", "key"), [
    ("score", {"kalman": {"gate": 3.0}}, "params score.kalman.gate"),
    ("cluster", {"hdbscan": {"min_samples": 2, "min_sample": 3}}, "params cluster.hdbscan.min_sample"),
    ("extract", {"tolerance": {"gt": 1.0}}, "params extract.tolerance"),
])
def test_unknown_keys_are_named_at_any_depth(section, values, key):
    with pytest.raises(ConfigError, match=rf"^{key}: unknown key; known keys: "):
        config.section(section, values)


@pytest.mark.parametrize(("section", "values", "message"), [
    ("cluster", {"lidar_pad": "64"}, r"params cluster.lidar_pad: expected an integer, got '64' \(str\)"),
    ("cluster", {"background": {"enabled": "yes"}}, r"params cluster.background.enabled: expected true or false"),
    ("cluster", {"splits": {"train": "mavic2"}}, r"params cluster.splits.train: expected a list"),
    ("extract", {"on_bad_message": "ignore"}, r"params extract.on_bad_message: 'ignore' \(str\) is not one of "
                                              r"error, skip"),
    ("extract", {"tolerance_ms": {"gt": "100"}}, r"params extract.tolerance_ms.gt: expected a number"),
    ("score", {"kalman": {"max_coast_s": True}}, r"params score.kalman.max_coast_s: expected a number"),
    ("synth", {"topics": {"lidar": "/x"}}, r"params synth: topics: unknown modality 'lidar'"),
])
def test_wrong_types_and_values_are_named(section, values, message):
    with pytest.raises(ConfigError, match=message):
        config.section(section, values)


def test_values_are_converted_to_their_declared_types():
    params = config.section("cluster", {"radar_max_range_m": 60, "splits": {"train": ["m300"]}})
    assert isinstance(params.radar_max_range_m, float) and params.splits == {"train": ["m300"]}
    extract = config.section("extract", {"on_bad_message": "skip", "required": ["mid360", "gt"]})
    assert extract.on_bad_message is OnBadMessage.skip and extract.required == ("mid360", "gt")
    assert config.section("score", None) == ScoreParams()


def test_train_variants_override_shared_values_and_are_checked():
    section = {"epochs": 3, "loss": "smooth_l1", "variants": {"a": {"loss": "rmse"}, "b": None}}
    assert train_variant(section, "a").train.loss is Loss.rmse and train_variant(section, "a").train.epochs == 3
    assert train_variant(section, "b").train.loss is Loss.smooth_l1
    with pytest.raises(ConfigError, match=r"params train.variants.a.attentionn: unknown key"):
        train_variant({"variants": {"a": {"attentionn": "token"}}}, "a")
    with pytest.raises(ConfigError, match=r"params train.epochs: expected an integer"):
        train_variant({"epochs": 2.5, "variants": {"a": {}}}, "a")
    with pytest.raises(ConfigError, match=r"no variant 'c'"):
        train_variant(section, "c")


def test_on_request_variants_are_trained_by_name_and_named_once():
    section = {"epochs": 3, "variants": {"a": {}}, "on_request": {"extra": {"loss": "rmse"}}}
    assert train_variant(section, "extra").train.loss is Loss.rmse and train_variant(section, "extra").train.epochs == 3
    with pytest.raises(ConfigError, match=r"^params train.on_request.a: also under train.variants"):
        train_variant({"variants": {"a": {}}, "on_request": {"a": {}}}, "a")
    with pytest.raises(ConfigError, match=r"no variant 'c' \(variants and on_request: a, extra\)"):
        train_variant(section, "c")


def test_the_demo_trains_its_variants_and_leaves_the_on_request_ones_to_the_user():
    """dvc.yaml trains `train.variants` only; every `train.on_request` variant is a valid variant."""
    params = yaml.safe_load((Path(__file__).resolve().parent.parent / "params.yaml").read_text())
    train = params["train"]
    assert train["on_request"] and not train["on_request"].keys() & train["variants"].keys()
    for name in train["on_request"]:
        assert train_variant(train, name).name == name
    assert "${train.variants}" in (Path(__file__).resolve().parent.parent / "dvc.yaml").read_text()


def test_fingerprint_ignores_workers_only():
    assert config.fingerprint(ClusterParams(workers=1)) == config.fingerprint(ClusterParams(workers=2))
    assert config.fingerprint(ClusterParams(lidar_pad=32)) != config.fingerprint(ClusterParams())


def test_the_cli_prints_one_line_naming_the_key_and_exits_2(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"cluster": {"background": {"voxel_m": 0.5, "voxels": 1}}}))
    (tmp_path / "extracted").mkdir()
    result = CliRunner().invoke(app, ["cluster", str(tmp_path / "extracted"), str(tmp_path / "shards"),
                                      "--params", str(params)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "params cluster.background.voxels: unknown key" in lines[0]
    assert not (tmp_path / "shards").exists()


def test_the_old_tracks_key_is_named_with_its_new_name(tmp_path):
    with pytest.raises(ConfigError, match=r"^params cluster.tracks is now cluster.tracklets "):
        config.section("cluster", {"tracks": {"block_frames": 20}})
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"cluster": {"tracks": {"block_frames": 20}}}))
    (tmp_path / "extracted").mkdir()
    result = CliRunner().invoke(app, ["cluster", str(tmp_path / "extracted"), str(tmp_path / "shards"),
                                      "--params", str(params)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "params cluster.tracks is now cluster.tracklets" in lines[0]


def test_records_read_back_checked(tmp_path):
    with pytest.raises(FormatError, match=r"manifest.json.lidar_pad: expected an integer"):
        ShardManifest.from_json('{"lidar_pad": "64"}', "manifest.json")
