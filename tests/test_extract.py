"""extract: exact round trips from every bag form, alignment, and clean failures."""

from __future__ import annotations

import json
import subprocess
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.config import ExtractParams, GtMode
from pipeline.recording.align import nearest, order_stream
from pipeline.schema import SPILL_DIR_PREFIX
from pipeline.synth.world import FlightSim
from stages import extract
from stages.cli import app
from tests.bagtools import GENUINE_FRAME_WRITER, point_stamped, pointcloud2, ros1_to_mcap, write_ros1, xyz_cloud
from tests.conftest import SYSTEM_PYTHON, needs_rosbag, tiny_world

SEQ = "2023-08-24-11-31-05_mavic3"
PARAMS = ExtractParams(topics={"mid360": "/livox/lidar", "avia": "/livox/avia",
                                       "radar": "/radar_enhanced_pcl", "gt": "/leica/point/relative"})


def _points(row, modality: str) -> np.ndarray:
    return np.asarray(row[f"{modality}_xyz"], np.float32).reshape(-1, 3)


def _expected(sim: FlightSim, modality: str) -> dict[int, object]:
    return {f.stamp_ns: f for f in sim.frames(modality)}


def _interpolated_truth(gt: dict, stamp_ns: int):
    """The written ground truth, linear between the samples around the stamp (<= 250 ms apart)."""
    stamps = sorted(gt)
    before = [t for t in stamps if t <= stamp_ns]
    after = [t for t in stamps if t > stamp_ns]
    if before and before[-1] == stamp_ns:
        return gt[stamp_ns].xyz[0].astype(float)
    if not before or not after or after[0] - before[-1] > 250_000_000:
        return None
    a, b = before[-1], after[0]
    w = (stamp_ns - a) / (b - a)
    return (1 - w) * gt[a].xyz[0].astype(float) + w * gt[b].xyz[0].astype(float)


@pytest.mark.parametrize("key", ["ros1-none", "ros1-lz4", "ros1-bz2", "rosbag2-mcap", "rosbag2-sqlite3"])
def test_synth_bags_extract_to_exactly_what_was_written(tiny_bags, tmp_path, key):
    summary = extract.run(PARAMS, [tiny_bags[key]], tmp_path, quiet=True)
    assert summary.run.sequences == [SEQ]
    table = pq.read_table(tmp_path / f"{SEQ}.parquet")
    assert table.schema.metadata[b"format"] == b"mmaud-pipe/extracted"
    rows = table.to_pylist()
    sim = FlightSim(tiny_world(), 1)
    truth = {m: _expected(sim, m) for m in ("mid360", "avia", "radar", "gt")}
    assert [r["stamp_ns"] for r in rows] == sorted(truth["mid360"])
    for row in rows:
        for modality in ("mid360", "avia", "radar"):
            if not row[f"{modality}_valid"]:
                continue
            frame = truth[modality][row[f"{modality}_stamp_ns"]]
            keep = frame.xyz.any(axis=1)
            np.testing.assert_array_equal(_points(row, modality), frame.xyz[keep])
            assert row[f"{modality}_num_points"] == keep.sum()
            if modality != "radar":  # per-point scan times kept (a float64 of absolute ns: 256 ns steps)
                np.testing.assert_allclose(row[f"{modality}_time_offset_ns"], frame.time_offset_ns[keep], atol=256)
            assert row[f"{modality}_offset_ns"] == row[f"{modality}_stamp_ns"] - row["stamp_ns"]
        np.testing.assert_array_equal(np.asarray(row["radar_doppler"], np.float32),
                                      truth["radar"][row["radar_stamp_ns"]].doppler if row["radar_valid"] else [])
        expected = _interpolated_truth(truth["gt"], row["stamp_ns"])
        if expected is None:
            assert not row["gt_valid"] and row["gt_x_m"] is None
        else:
            assert row["gt_valid"]
            np.testing.assert_allclose([row["gt_x_m"], row["gt_y_m"], row["gt_z_m"]], expected, rtol=0, atol=1e-9)
            assert np.isfinite([row["gt_vx_mps"], row["gt_vy_mps"], row["gt_vz_mps"]]).all()
        if row["gt_stamp_ns"] is not None:  # the nearest sample, within tolerance
            assert row["gt_stamp_ns"] in truth["gt"] and abs(row["gt_offset_ns"]) <= 100_000_000
    valid = np.array([r["gt_valid"] for r in rows])
    assert valid.any() and not valid.all()  # late start, early end and the gap leave rows without GT
    assert rows[0]["drone"] == "mavic3" and rows[0]["class_id"] == 1


def test_parallel_workers_give_identical_bytes(tiny_bags, tmp_path):
    extract.run(PARAMS, [tiny_bags["ros1-bz2"]], tmp_path / "w1", quiet=True)
    extract.run(replace(PARAMS, workers=2), [tiny_bags["ros1-bz2"]], tmp_path / "w2", quiet=True)
    for name in (f"{SEQ}.parquet", f"{SEQ}.summary.json"):
        assert (tmp_path / "w1" / name).read_bytes() == (tmp_path / "w2" / name).read_bytes()


def _files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


@pytest.mark.parametrize("in_flight", [1, 2, 3])
def test_overlapped_sequences_hold_at_most_the_bound_and_give_the_same_bytes(small_extracted, tmp_path, monkeypatch,
                                                                            in_flight):
    """Four sequences: with one worker the tasks run here, in order, so the spill folders that
    exist while each sequence is written show the overlap (the next sequence is decoded before
    the last one is written) and its bound."""
    spills_at_write: list[int] = []
    finish = extract.finish_sequence

    def counting_finish(job, ticker):
        spills_at_write.append(len(list(job.out_dir.glob(f"{SPILL_DIR_PREFIX}*"))))
        return finish(job, ticker)

    monkeypatch.setattr(extract, "finish_sequence", counting_finish)
    params = ExtractParams(workers=1, sequences_in_flight=in_flight)
    summary = extract.run(params, [small_extracted.parent / "bags"], tmp_path / "x", quiet=True)
    assert len(spills_at_write) == 4 and max(spills_at_write) == in_flight
    assert _files(tmp_path / "x") == _files(small_extracted)
    assert summary.task_cpu_s > 0 and 0 < summary.driver_cpu_s < summary.task_cpu_s
    assert not list((tmp_path / "x").glob(f"{SPILL_DIR_PREFIX}*"))


def test_two_workers_and_three_sequences_in_flight_give_the_bytes_of_one(small_extracted, tmp_path):
    extract.run(ExtractParams(workers=2, sequences_in_flight=3), [small_extracted.parent / "bags"], tmp_path / "x",
                quiet=True)
    assert _files(tmp_path / "x") == _files(small_extracted)


def test_rerun_skips_finished_sequences(tiny_bags, tmp_path):
    first = extract.run(PARAMS, [tiny_bags["ros1-none"]], tmp_path, quiet=True)
    before = (tmp_path / f"{SEQ}.parquet").stat().st_mtime_ns
    second = extract.run(PARAMS, [tiny_bags["ros1-none"]], tmp_path, quiet=True)
    assert first.skipped_already_done == [] and second.skipped_already_done == [SEQ]
    assert (tmp_path / f"{SEQ}.parquet").stat().st_mtime_ns == before


def test_ros1_profile_mcap_matches_the_ros1_bag(tiny_bags, tmp_path):
    """ROS1-profile MCAP (what `mcap convert x.bag` writes) is read with `mcap`, not rosbags."""
    src = tiny_bags["ros1-none"]
    mcap_dir = tmp_path / "mcap"
    mcap_dir.mkdir()
    for bag in sorted(src.glob("*.bag")):
        ros1_to_mcap(bag, mcap_dir / f"{bag.stem}.mcap")
    extract.run(PARAMS, [src], tmp_path / "a", quiet=True)
    extract.run(PARAMS, [mcap_dir], tmp_path / "b", quiet=True)
    a = pq.read_table(tmp_path / "a" / f"{SEQ}.parquet")
    b = pq.read_table(tmp_path / "b" / f"{SEQ}.parquet")
    assert a.replace_schema_metadata(None).equals(b.replace_schema_metadata(None))


LAYOUTS = {
    # name: (numpy dtype, PointFields (name, offset, datatype), point_step, bigendian)
    "float64_padded": (np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f8", "<f8", "<f8", "<f4"],
                                 "offsets": [0, 8, 16, 28], "itemsize": 40}),
                       [("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 28, 7)], 40, False),
    "bigendian": (np.dtype({"names": ["x", "y", "z"], "formats": [">f4", ">f4", ">f4"], "offsets": [0, 4, 8],
                            "itemsize": 16}), [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 16, True),
    "livox2_unaligned": (np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
                                   "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"],
                                   "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 26}),
                         [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("tag", 16, 2),
                          ("line", 17, 2), ("timestamp", 18, 8)], 26, False),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("height", [1, 2])
def test_odd_pointcloud2_layouts_round_trip(tmp_path, layout, height):
    dtype, fields, step, big = LAYOUTS[layout]
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000
    records, expected = [], {}
    for k in range(3):
        pts = np.zeros(8, dtype)
        xyz = rng.uniform(-20, 20, (8, 3)).astype(np.float32)
        xyz[1] = 0.0  # no return
        xyz[2, 0] = np.nan  # non-finite
        for i, axis in enumerate("xyz"):
            pts[axis] = xyz[:, i]
        stamp = t0 + k * 100_000_000
        records.append(("/cloud", "sensor_msgs/msg/PointCloud2", stamp + 20_000_000,
                        pointcloud2(stamp, pts, fields=fields, point_step=step, height=height, bigendian=big,
                                    row_pad=4)))
        expected[stamp] = xyz[[0, *range(3, 8)]]
    write_ros1(tmp_path / "odd.bag", records)
    summary = extract.run(ExtractParams(), [tmp_path / "odd.bag"], tmp_path / "out", quiet=True)
    stats = json.loads((tmp_path / "out" / "odd.summary.json").read_text())
    assert stats["decoded"]["rows_zero"] == {"mid360": 3} and stats["decoded"]["rows_nonfinite"] == {"mid360": 3}
    for row in pq.read_table(tmp_path / "out" / "odd.parquet").to_pylist():
        np.testing.assert_array_equal(_points(row, "mid360"), expected[row["stamp_ns"]])
    assert summary.run.rows == 3


@needs_rosbag
@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_bags_written_by_genuine_rosbag_extract_exactly(tmp_path, compression):
    script = GENUINE_FRAME_WRITER + textwrap.dedent("""
        import sys
        bag = rosbag.Bag(sys.argv[1], "w", compression=sys.argv[2])
        for k in range(5):
            write_frame(bag, k)
        bag.close()
    """)
    bag = tmp_path / "genuine.bag"
    subprocess.run([SYSTEM_PYTHON, "-c", script, str(bag), compression], check=True)
    extract.run(ExtractParams(), [bag], tmp_path / "out", quiet=True)
    rows = pq.read_table(tmp_path / "out" / "genuine.parquet").to_pylist()
    assert [r["stamp_ns"] for r in rows] == [1_700_000_000_000_001_234 + k * 100_000_000 for k in range(5)]
    for k, row in enumerate(rows):
        np.testing.assert_array_equal(_points(row, "mid360"),
                                      np.array([(k + 0.5, 1.25 * i, -1.5) for i in range(4)], np.float32))
        assert row["mid360_intensity"] == [0.0, 1.0, 2.0, 3.0]
        assert _points(row, "radar").tolist() == [[1.0, 2.0, float(k)]] and row["radar_doppler"] == [0.5 * k]
        assert row["radar_offset_ns"] == 20_000_000 and row["gt_offset_ns"] == 10_000_000
        if k == 0:  # the first ground-truth sample comes 10 ms after the first frame
            assert not row["gt_valid"]
        else:  # 90 % of the way from sample k-1 to sample k
            assert row["gt_x_m"] == pytest.approx(10.0 + k - 0.1) and (row["gt_y_m"], row["gt_z_m"]) == (2.0, 3.0)
            assert row["gt_vx_mps"] == pytest.approx(10.0)


def _write_challenge(root: Path) -> None:
    rng = np.random.default_rng(1)
    for split, has_gt in (("train", True), ("val", False)):
        seq = root / split / "seq0001"
        for folder in ("lidar_360", "livox_avia", "radar_enhance_pcl", "ground_truth", "class"):
            if has_gt or folder not in ("ground_truth", "class"):
                (seq / folder).mkdir(parents=True)
        for k in range(4):
            sec = 1706255621 + k // 10
            usec = 600227 + 100000 * (k % 10)
            cloud = np.zeros((96, 3))
            cloud[:10] = rng.uniform(-5, 5, (10, 3))
            np.save(seq / "lidar_360" / f"{sec}.{usec:06d}.npy", cloud)
            np.save(seq / "livox_avia" / f"{sec}.{usec + 4000:06d}.npy", np.zeros((240, 3)))
            radar = np.zeros((0,)) if k % 2 else rng.uniform(-5, 5, (3, 3))
            np.save(seq / "radar_enhance_pcl" / f"{sec}.{usec + 9000:06d}.npy", radar)
            if has_gt:
                np.save(seq / "ground_truth" / f"{sec}.{usec + 20000:06d}.npy", np.array([1.0 + k, 2.0, 3.0]))
                np.save(seq / "class" / f"{sec}.{usec + 20000:06d}.npy", np.array([2]))


def test_challenge_folders_extract_with_empty_radar_and_no_val_ground_truth(tmp_path):
    _write_challenge(tmp_path / "challenge")
    summary = extract.run(ExtractParams(), [tmp_path / "challenge"], tmp_path / "out", quiet=True)
    assert summary.run.sequences == ["train-seq0001", "val-seq0001"]
    train = pq.read_table(tmp_path / "out" / "train-seq0001.parquet").to_pylist()
    val = pq.read_table(tmp_path / "out" / "val-seq0001.parquet").to_pylist()
    files = sorted((tmp_path / "challenge/train/seq0001/lidar_360").glob("*.npy"))
    for row, path in zip(train, files, strict=True):
        cloud = np.load(path)
        np.testing.assert_array_equal(_points(row, "mid360"), cloud[cloud.any(axis=1)].astype(np.float32))
        assert row["avia_valid"] and row["avia_num_points"] == 0
        assert row["gt_offset_ns"] == 20_000_000 and row["class_id"] == 2
    # ground truth 20 ms after each frame, interpolated: none before the first sample
    assert [r["gt_valid"] for r in train] == [False, True, True, True]
    assert [r["gt_x_m"] for r in train[1:]] == pytest.approx([1.8, 2.8, 3.8])
    assert [r["radar_num_points"] for r in train] == [3, 0, 3, 0]
    assert train[0]["stamp_ns"] == 1_706_255_621_600_227_000
    assert not any(r["gt_valid"] for r in val) and val[0]["class_id"] == -1


# --- alignment with hand-picked stamps ------------------------------------------------------------

def test_nearest_picks_the_closest_within_tolerance():
    ref = np.array([100, 200, 300, 400, 1000])
    cand = np.array([90, 149, 151, 260, 1200])
    m = nearest(ref, cand, tolerance_ns=50)
    assert m.index.tolist() == [0, 2, 3, -1, -1]  # 200: 151 (49) beats 149 (51); 300: 260; 400: none
    assert m.offset_ns.tolist() == [-10, -49, -40, 0, 0]
    tie = nearest(np.array([150]), np.array([100, 200]), tolerance_ns=60)
    assert tie.index.tolist() == [0]  # ties go to the earlier frame


def test_order_stream_sorts_and_counts_duplicates_and_reordering():
    order = order_stream(np.array([10, 30, 20, 30, 40, 40, 50]))
    assert order.keep.tolist() == [0, 2, 1, 4, 6]
    assert order.out_of_order == 1 and order.duplicates == 2


def test_bag_with_duplicate_and_out_of_order_stamps_is_cleaned_and_counted(tmp_path):
    t0 = 1_700_000_000_000_000_000
    stamps = [0, 100, 300, 200, 300, 400]  # ms; 300 repeats, 200 arrives late
    records = [("/livox/lidar", "sensor_msgs/msg/PointCloud2", t0 + (i + 1) * 10**8,
                xyz_cloud(t0 + s * 1_000_000, np.full((2, 3), i + 1.0))) for i, s in enumerate(stamps)]
    records += [("/gt", "geometry_msgs/msg/PointStamped", t0 + 10**9, point_stamped(t0 + 195_000_000, (1, 2, 3)))]
    write_ros1(tmp_path / "dup.bag", records)
    extract.run(ExtractParams(gt_mode=GtMode.nearest), [tmp_path / "dup.bag"], tmp_path / "out", quiet=True)
    summary = json.loads((tmp_path / "out" / "dup.summary.json").read_text())
    assert summary["alignment"]["streams"]["mid360"] == {"frames": 6, "out_of_order": 1, "duplicate_stamps": 1}
    rows = pq.read_table(tmp_path / "out" / "dup.parquet").to_pylist()
    assert [(r["stamp_ns"] - t0) // 1_000_000 for r in rows] == [0, 100, 200, 300, 400]
    assert [r["mid360_xyz"][0] for r in rows] == [1.0, 2.0, 4.0, 3.0, 6.0]  # first copy of 300 kept
    assert [r["gt_valid"] for r in rows] == [False, True, True, False, False]  # 195 ms within 100 ms


# --- bad input: one line, non-zero exit, nothing partial, earlier outputs untouched -------------------

def _cli(args: list[str]):
    result = CliRunner().invoke(app, args)
    return result.exit_code, (result.stderr or "") + (result.stdout or "")


@pytest.fixture
def good_output(tiny_bags, tmp_path) -> Path:
    out = tmp_path / "out"
    extract.run(PARAMS, [tiny_bags["ros1-none"]], out, quiet=True)
    return out


def _assert_clean_failure(code: int, text: str, out: Path, must_name: str, before: dict[str, bytes]) -> None:
    assert code != 0
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), text
    assert must_name in text and "Traceback" not in text
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {k: v for k, v in after.items() if k in before} == before  # earlier outputs untouched
    assert not [n for n in after if n.startswith(".") or (n.endswith(".parquet") and n not in before)]


def _snapshot(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in out.iterdir()}


def test_truncated_bag(tiny_bags, good_output, tmp_path):
    src = tiny_bags["ros1-bz2"] / f"{SEQ}.bag"
    bad = tmp_path / "trunc.bag"
    bad.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q"])
    _assert_clean_failure(code, text, good_output, "trunc.bag", before)


def test_corrupt_chunk(tiny_bags, good_output, tmp_path):
    data = bytearray((tiny_bags["ros1-bz2"] / f"{SEQ}.bag").read_bytes())
    for i in range(6000, 6400):
        data[i] ^= 0x5A
    bad = tmp_path / "corrupt.bag"
    bad.write_bytes(bytes(data))
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q"])
    _assert_clean_failure(code, text, good_output, "corrupt.bag", before)


def test_empty_bag(good_output, tmp_path):
    bad = write_ros1(tmp_path / "empty.bag", [])
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q"])
    _assert_clean_failure(code, text, good_output, "empty.bag", before)


def test_wrong_message_type_on_mapped_topic(good_output, tmp_path):
    t0 = 1_700_000_000_000_000_000
    bad = write_ros1(tmp_path / "wrongtype.bag", [("/livox/lidar", "geometry_msgs/msg/PointStamped", t0,
                                                   point_stamped(t0, (1, 2, 3)))])
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q", "--topic", "mid360=/livox/lidar"])
    _assert_clean_failure(code, text, good_output, "/livox/lidar", before)


def test_missing_required_topic_lists_the_topics(good_output, tmp_path):
    t0 = 1_700_000_000_000_000_000
    bad = write_ros1(tmp_path / "nolidar.bag", [("/leica/point/relative", "geometry_msgs/msg/PointStamped", t0,
                                                 point_stamped(t0, (1, 2, 3)))])
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q"])
    _assert_clean_failure(code, text, good_output, "/leica/point/relative", before)
    assert "mid360" in text


def test_point_step_inconsistent_with_data(good_output, tmp_path):
    t0 = 1_700_000_000_000_000_000
    msg = xyz_cloud(t0, np.ones((4, 3)))
    msg.row_step = 60  # claims 5 points of 12 bytes, holds 4
    bad = write_ros1(tmp_path / "badstep.bag", [("/livox/lidar", "sensor_msgs/msg/PointCloud2", t0, msg)])
    before = _snapshot(good_output)
    code, text = _cli(["extract", str(bad), str(good_output), "-q"])
    _assert_clean_failure(code, text, good_output, "badstep.bag", before)
    assert "/livox/lidar" in text and str(t0) in text


def test_skip_mode_counts_bad_messages_instead(tmp_path):
    t0 = 1_700_000_000_000_000_000
    good = [("/livox/lidar", "sensor_msgs/msg/PointCloud2", t0 + k * 10**8, xyz_cloud(t0 + k * 10**8, np.ones((2, 3))))
            for k in range(3)]
    broken = xyz_cloud(t0 + 5 * 10**8, np.ones((2, 3)))
    broken.row_step = 99
    write_ros1(tmp_path / "mixed.bag", [*good, ("/livox/lidar", "sensor_msgs/msg/PointCloud2", t0 + 5 * 10**8, broken)])
    extract.run(ExtractParams(on_bad_message="skip"), [tmp_path / "mixed.bag"], tmp_path / "out", quiet=True)
    summary = json.loads((tmp_path / "out" / "mixed.summary.json").read_text())
    assert summary["decoded"]["bad_messages"] == {"mid360": 1} and summary["alignment"]["rows"] == 3


def test_sequence_names_from_files_stay_inside_the_output(tmp_path):
    from pipeline.errors import InputError
    from stages.discover import safe_name as _safe_name

    for hostile in ("../../etc/passwd", "/abs/path", "a/b\\c", "seq 1;rm", ".hidden"):
        name = _safe_name(hostile)
        assert "/" not in name and "\\" not in name and not name.startswith(".")
        assert (tmp_path / f"{name}.parquet").resolve().parent == tmp_path.resolve()
    with pytest.raises(InputError):
        _safe_name("..")


def test_topic_detection_by_type_hints_and_ambiguity():
    from pipeline.errors import TopicError
    from pipeline.recording.topics import resolve_topics

    available = {"/livox/lidar": "sensor_msgs/msg/PointCloud2", "/livox/avia": "livox_ros_driver/msg/CustomMsg",
                 "/radar_pcl": "sensor_msgs/msg/PointCloud", "/leica/point/relative": "geometry_msgs/msg/PointStamped"}
    assert resolve_topics(available, {}, ("mid360",), "bag") == {
        "mid360": "/livox/lidar", "avia": "/livox/avia", "radar": "/radar_pcl", "gt": "/leica/point/relative"}
    two_clouds = {"/front/points": "sensor_msgs/msg/PointCloud2", "/rear/points": "sensor_msgs/msg/PointCloud2"}
    with pytest.raises(TopicError, match=r"ambiguous between /front/points, /rear/points.*--topic mid360"):
        resolve_topics(two_clouds, {}, ("mid360",), "bag")
    assert resolve_topics(two_clouds, {"mid360": "/rear/points"}, ("mid360",), "bag")["mid360"] == "/rear/points"


@pytest.mark.parametrize("msgtype", ["geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry"])
def test_pose_and_odometry_ground_truth(tmp_path, msgtype):
    from tests.bagtools import ROS1, header

    t0 = 1_700_000_000_000_000_000
    T = ROS1.types
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=1.5, y=-2.0, z=7.25),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1))
    if msgtype.endswith("PoseStamped"):
        gt = T[msgtype](header=header(t0 + 10_000_000), pose=pose)
    else:
        cov = np.zeros(36)
        twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                             angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0))
        gt = T[msgtype](header=header(t0 + 10_000_000), child_frame_id="drone",
                        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))
    cloud = xyz_cloud(t0, np.ones((2, 3)))
    write_ros1(tmp_path / "pose.bag", [("/livox/lidar", "sensor_msgs/msg/PointCloud2", t0, cloud),
                                       ("/gt", msgtype, t0 + 20_000_000, gt)])
    extract.run(ExtractParams(gt_mode=GtMode.nearest), [tmp_path / "pose.bag"], tmp_path / "out", quiet=True)
    row = pq.read_table(tmp_path / "out" / "pose.parquet").to_pylist()[0]
    assert (row["gt_x_m"], row["gt_y_m"], row["gt_z_m"]) == (1.5, -2.0, 7.25) and row["gt_offset_ns"] == 10_000_000
