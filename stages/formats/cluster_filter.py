"""The LSTM cluster filter on disk: `data/shards/filter/` (weights + config + test metrics).

Written by `cluster` beside the shards it filtered; safetensors, config in the metadata too.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline import mapping
from pipeline.cluster.lstm_filter import ClusterLSTM, config_dict
from pipeline.config import ClusterFilterParams
from pipeline.errors import FormatError
from pipeline.records import FilterMetrics
from pipeline.schema import FILTER_CONFIG, FILTER_WEIGHTS
from stages.formats.atomic import atomic_path, sha256_file, write_bytes_atomic


def save_cluster_filter(model: ClusterLSTM, directory: Path, params: ClusterFilterParams,
                        test_metrics: FilterMetrics | None) -> dict[str, str]:
    """The LSTM filter's weights and config (+ its test metrics); returns their sha256."""
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / FILTER_WEIGHTS
    with atomic_path(weights) as tmp:
        tensors = {k: v.contiguous() for k, v in model.state_dict().items()}
        save_file(tensors, str(tmp), metadata={"config": json.dumps(config_dict(params), sort_keys=True)})
    config = directory / FILTER_CONFIG
    metrics = mapping.plain(test_metrics) if test_metrics else {}
    write_bytes_atomic(config, (json.dumps({"config": config_dict(params), "test_metrics": metrics},
                                           indent=2, sort_keys=True) + "\n").encode())
    return {p.name: sha256_file(p) for p in (weights, config)}


def load_cluster_filter(directory: Path) -> tuple[ClusterLSTM, ClusterFilterParams]:
    """A filter written by `save_cluster_filter` (e.g. `data/shards/filter/` of a training run)."""
    from safetensors.torch import load_file

    config_path = directory / FILTER_CONFIG
    fix = "point --filter at the filter/ directory a `mmaud-pipe cluster` run wrote beside its shards"
    try:
        config = json.loads(config_path.read_text())["config"]
        values = {k: v for k, v in config.items() if k not in ("model", "input_size")}
        params = mapping.build(ClusterFilterParams, values, str(config_path), FormatError)
        model = ClusterLSTM(params.hidden_size, params.num_layers, params.position)
        model.load_state_dict(load_file(str(directory / FILTER_WEIGHTS)))
    except FormatError as err:
        raise FormatError(f"{err}; {fix}") from err
    except (OSError, KeyError, ValueError, RuntimeError) as err:
        raise FormatError(f"{directory}: not a trained LSTM filter ({type(err).__name__}: {err}); {fix}") from err
    model.eval()
    return model, params
