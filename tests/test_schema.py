"""pipeline/schema.py is the one place that names columns: its groups name columns of the
schemas they serve, and no other module spells a column of those groups out."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

from pipeline import schema
from pipeline.dataset import ModelInputs, SampleBatch
from stages.formats.foreground import CARRIED

ROOT = Path(__file__).resolve().parents[1]


def test_frame_columns_lead_the_extracted_row_and_travel_into_the_shard_row():
    extracted, shard = schema.EXTRACT_SCHEMA.names, schema.shard_schema(8, 4).names
    assert extracted[: len(schema.FRAME_COLUMNS)] == list(schema.FRAME_COLUMNS)
    for name in (*schema.FRAME_COLUMNS, *schema.FRAME_TRUTH_COLUMNS):
        assert name in extracted and name in shard, name


def test_each_modality_column_that_the_extracted_schema_has_is_its_modality_columns_field():
    named = {name for m in schema.MODALITIES for name in schema.modality_columns(m)}
    rest = set(schema.EXTRACT_SCHEMA.names) - named - set(schema.FRAME_COLUMNS)
    assert rest == {*schema.GT_POSITION_COLUMNS, *schema.GT_VELOCITY_COLUMNS}


def test_clusters_spill_carries_extracted_columns_only():
    assert set(CARRIED) <= set(schema.EXTRACT_SCHEMA.names)
    assert len(set(CARRIED)) == len(CARRIED)


def test_trajectory_world_truth_and_predictions_name_axes_alike():
    assert schema.position_columns("") == ("x_m", "y_m", "z_m")
    assert schema.velocity_columns("gt_") == ("gt_vx_mps", "gt_vy_mps", "gt_vz_mps")
    assert schema.method_sigma_columns("lstm") == ("lstm.std_x_m", "lstm.std_y_m", "lstm.std_z_m")
    for declared in (schema.TRAJECTORY_SCHEMA, schema.WORLD_TRUTH_SCHEMA):
        assert {*schema.position_columns(""), *schema.velocity_columns("")} <= set(declared.names)


def _grouped_column_names() -> set[str]:
    """Names schema.py builds from a pattern (modality, truth, axis): a module that spells one
    out has restated the schema. A record field named as its column (ModelInputs, SampleBatch:
    the shard codec reads the column of each field by the field's name) is not a restatement."""
    grouped = {name for m in schema.MODALITIES for name in schema.modality_columns(m)}
    grouped |= {*schema.FRAME_TRUTH_COLUMNS, *schema.position_columns(""), *schema.velocity_columns("")}
    fields = {f.name for record in (ModelInputs, SampleBatch) for f in dataclasses.fields(record)}
    return grouped - fields


def test_no_module_but_schema_spells_out_a_grouped_column_name():
    grouped = _grouped_column_names()
    assert {"gt_x_m", "avia_xyz", "radar_age_ns", "x_m"} <= grouped  # the check would see these
    found = []
    for package in ("pipeline", "stages"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == ROOT / "pipeline" / "schema.py":
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Constant) and node.value in grouped:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not found, "column names restated outside pipeline/schema.py (take them from there):\n" + "\n".join(found)
