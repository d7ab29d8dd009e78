"""The evaluation (pipeline/evaluation/): the score stage's contract, tables, plots and
submission, and the like-with-like rules of its methods."""

from __future__ import annotations

import csv
import json

import numpy as np

from pipeline.config import ScoreParams, train_variant
from stages import score
from stages import train as train_stage


def test_score_stage_writes_the_contract_tables_plots_and_submission(small_shards, small_extracted, tmp_path):
    models = tmp_path / "models"
    base = {"epochs": 2, "width": 32, "head_hidden": 16, "variants": {
        "fusion_paper": {"attention": "paper"}, "fusion_rmse": {"loss": "rmse"}, "radar_only": {"modalities": "radar"},
        "fusion_nll": {"radar_motion": True, "uncertainty": True, "reference_input": "range"},
        "temporal_causal": {"radar_motion": True, "temporal": {"bidirectional": False, "window_frames": 16}}}}
    for name in base["variants"]:
        train_stage.run(train_variant(base, name), small_shards, models / name, quiet=True)
    assert (models / "fusion_paper" / "curve.png").read_bytes()[:4] == b"\x89PNG"
    params = ScoreParams(bootstrap=ScoreParams().bootstrap.__class__(replicates=200), pools={"every": ["*"]})
    summary = score.run(params, small_shards, models, tmp_path / "out", metrics_path=tmp_path / "score.json",
                        report_path=tmp_path / "score.md", plots_dir=tmp_path / "plots")
    contract = json.loads((tmp_path / "score.json").read_text())
    assert contract["test_sequences"] == summary.test_sequences and len(contract["test_sequences"]) >= 1
    kinds = {r["kind"] for r in contract["methods"].values()}
    assert kinds == {"sanity", "baseline", "learned", "oracle"}
    for name in ("constant", "hold_last_cluster", "hold_last_radar", "reference_only:causal", "kalman:tracker",
                 "kalman:smoother", "fusion_paper:causal", "fusion_paper:both", "radar_only:both", "fusion_rmse:none",
                 "candidates:smoother", "candidates:tracker", "fusion_nll:smoother", "fusion_nll:tracker",
                 "temporal_causal:gru"):
        r = contract["methods"][name]
        for key in ("position_rmse_m", "velocity_rmse_mps", "position_median_m", "position_p90_m",
                    "track_loss_share"):
            assert np.isfinite(r[key]), (name, key)
        assert r["position_rmse_ci95_lo_m"] <= r["position_rmse_m"] <= r["position_rmse_ci95_hi_m"], name
        assert r["velocity_rmse_ci95_lo_mps"] <= r["velocity_rmse_mps"] <= r["velocity_rmse_ci95_hi_mps"], name
        assert isinstance(r["causal"], bool)
    methods = contract["methods"]
    # causal end to end: neither the method nor its inputs look ahead; the kept Mid-360 clusters do
    assert all(methods[n]["causal"] for n in ("constant", "hold_last_radar", "radar_only:causal"))
    for name in ("kalman:tracker", "fusion_nll:tracker", "temporal_causal:gru", "hold_last_cluster"):
        assert methods[name]["estimator_causal"] and not methods[name]["causal"], name
    for name in ("kalman:smoother", "fusion_nll:smoother", "radar_only:both"):
        assert not methods[name]["estimator_causal"] and not methods[name]["causal"], name
    assert methods["kalman:smoother"]["velocity_source"] == "state"
    assert contract["methods"]["candidates:smoother"]["kind"] == "baseline"
    assert contract["methods"]["constant"]["velocity_source"] == "zero"
    assert set(contract["per_sequence"]["constant"]) == set(contract["test_sequences"])
    # the oracle association reads the truth: scored and shown, never judged
    oracles = [n for n, r in methods.items() if r["kind"] == "oracle"]
    assert sorted(oracles) == ["oracle_association:smoother", "oracle_association:tracker"]
    verdict_names = json.dumps(contract["verdict"])
    assert not any(n in verdict_names for n in oracles)
    # GOSPA (c = 2 m) never above the RMSE; a pool of every test flight reads the whole pool's figures
    assert contract["gospa"] == {"alpha": 2, "cutoff_m": 2.0, "order": 2}
    assert all(r["gospa_m"] <= r["position_rmse_m"] + 1e-4 for r in methods.values())
    every = contract["pools"]["every"]
    assert every["flights"] == contract["test_sequences"] and set(every["methods"]) == set(methods)
    assert all(every["methods"][n]["position_rmse_m"] == methods[n]["position_rmse_m"] for n in methods)
    report = (tmp_path / "score.md").read_text()
    assert "## Verdict" in report and "Best sanity row" in report and "Table 2" in report
    # the verdict stays at most a dozen lines however many methods are scored; every name is in the tables
    verdict = report.split("## Verdict", 1)[1].split("\n## ", 1)[0]
    bullets = [line for line in verdict.splitlines() if line.startswith("- ")]
    assert 6 <= len(bullets) <= 12 and len(methods) > 40, (len(bullets), len(methods))
    assert "`fusion_paper:*` (all" in verdict or "fusion_paper:both" in verdict
    assert "## Pool `every` beside the whole pool" in report and "(oracle: reads the truth)" in report
    rows = list(csv.reader((tmp_path / "out" / "mmaud_results.csv").open()))
    assert rows[0] == ["Sequence", "Timestamp", "Position", "Classification"]
    assert len(rows) - 1 == summary.coverage.samples
    assert rows[1][2].startswith("(") and rows[1][2].count(",") == 2 and len(rows[1][1].split(".")[1]) == 6
    assert sorted(p.name for p in (tmp_path / "plots").iterdir())[0].endswith(".png")
    # like with like: each label against sanity rows that look no further ahead; networks against their own anchor
    verdict = contract["verdict"]
    assert set(verdict["by_causality"]) <= {"yes", "estimator", "no"} and "no" in verdict["by_causality"]
    assert methods[verdict["by_causality"]["estimator"]["best_sanity_position"]]["estimator_causal"]
    assert verdict["against_anchor"]["radar_only:both"]["anchor"] == "reference_only_radar:both"
    assert verdict["against_anchor"]["fusion_paper:causal"]["anchor"] == "reference_only:causal"
    assert all(methods[n]["position_rmse_all_frames_m"] is None for n in methods)  # no world truth given
    # whole flights: every frame against the world's exact truth that synth wrote beside the bags
    world = score.run(params, small_shards, models, tmp_path / "out_world",
                      world_truth_dir=small_extracted.parent / "bags" / "world_truth")
    assert world.seeds["world"] == 0 and world.seeds["fusion_paper"] == 0
    for name in ("kalman:tracker", "fusion_nll:tracker", "constant"):
        r = world.methods[name]
        assert r.all_frames is not None and r.all_frames > r.frames  # the frames without recorded truth too
        assert r.position_rmse_all_frames_m is not None and r.position_rmse_all_frames_m > 0
        assert r.flights_not_locked is not None and 0 <= r.flights_not_locked <= len(world.test_sequences)
        assert r.position_rmse_first_s_m is not None
    locks = [world.per_sequence["kalman:tracker"][s].time_to_lock_s for s in world.test_sequences]
    assert all(t is None or 0 <= t <= 8.0 for t in locks)  # seconds into each (8 s) flight
    assert "## Whole flights" in (tmp_path / "score.md").read_text()


def test_radar_only_scores_do_not_move_when_the_lidar_points_do(small_shards, tmp_path):
    """A radar-only estimate sees no LiDAR anywhere: not in the network, its anchor or its gaps."""
    from pipeline.dataset import sequences_of
    from pipeline.evaluation.classical import per_frame_forms
    from pipeline.evaluation.methods import PerFrame, VariantName
    from pipeline.learning.model import has_evidence
    from pipeline.learning.train import predict
    from pipeline.records import MethodKind
    from stages.formats.models import load_model
    from stages.formats.shards import load_split

    base = {"epochs": 1, "width": 32, "head_hidden": 16, "variants": {"radar_only": {"modalities": "radar"}}}
    train_stage.run(train_variant(base, "radar_only"), small_shards, tmp_path / "radar_only", quiet=True)
    model, _ = load_model(tmp_path / "radar_only")
    batch = load_split(small_shards, "test")
    tracks = []
    for shift in (0.0, 25.0):
        moved = batch.select(np.arange(len(batch)))
        moved.lidar_points[:] = moved.lidar_points + shift
        moved.lidar_mask[:] = moved.lidar_mask if shift == 0 else ~moved.lidar_mask
        known = has_evidence(moved.lidar_mask, moved.radar_mask, model.config.modalities).numpy()
        est = PerFrame(VariantName("radar_only"), MethodKind.learned, "", predict(model, moved).astype(np.float64),
                       known)
        tracks.append({m.name: m.position_m for m in per_frame_forms(est, moved, sequences_of(moved), np.zeros(3),
                                                                      ScoreParams())})
    for name in tracks[0]:
        np.testing.assert_array_equal(tracks[0][name], tracks[1][name], err_msg=name)






def test_tune_never_reads_a_test_flight(small_shards, tmp_path):
    """The test flights' truth poisoned (moved 50 m): the tuned settings and every candidate's figure
    are the same, because tune reads only its own splits (and the params refuse the test split)."""
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq
    import pytest

    from pipeline.config import TuneParams
    from pipeline.errors import ConfigError
    from stages import tune

    poisoned = tmp_path / "poisoned"
    shutil.copytree(small_shards, poisoned)
    for shard in (poisoned / "test").glob("*.parquet"):
        table = pq.read_table(shard)
        for axis in "xyz":
            column = table.column(f"gt_{axis}_m")
            table = table.set_column(table.schema.get_field_index(f"gt_{axis}_m"), f"gt_{axis}_m",
                                     pa.array(column.to_numpy() + 50.0))
        pq.write_table(table, shard)
    tuning = TuneParams(splits=["train"], passes=1, grid={"smoother.process_noise": [4.0, 16.0],
                                                         "kalman.accel_noise_mps2": [1.0, 4.0]})
    clean = tune.run(tuning, ScoreParams(), small_shards, tmp_path / "clean" / "score.json", quiet=True)
    dirty = tune.run(tuning, ScoreParams(), poisoned, tmp_path / "dirty" / "score.json", quiet=True)
    assert (tmp_path / "clean" / "score.json").read_bytes() == (tmp_path / "dirty" / "score.json").read_bytes()
    assert clean.chosen == dirty.chosen and len(clean.candidates) == 4
    with pytest.raises(ConfigError, match="never the test split"):
        TuneParams(splits=["val", "test"])
