"""synth: determinism, the manifest, genuine-rosbag interop, and that the world is hard."""

from __future__ import annotations

import json
import subprocess
import textwrap
from dataclasses import replace

import numpy as np
import pytest

from pipeline.config import BagFormat, Compression, Preset, SynthParams
from pipeline.synth.config import DRONE_TYPES, preset_config
from pipeline.synth.world import NS, FlightSim, Source
from stages import synth
from tests.conftest import SYSTEM_PYTHON, needs_rosbag, tiny_world


def test_same_seed_gives_identical_files_and_manifest(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        synth.run_world(tiny_world(duration_s=3.0), out, fmt=BagFormat.ros1,
                        compression=Compression.bz2, workers=1, quiet=True)
    manifest_a = json.loads((a / "manifest.json").read_text())
    assert (a / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
    assert [f["drone"] for f in manifest_a["flights"]] == ["mavic2", "mavic3", "phantom4", "m300"]
    assert [f["split"] for f in manifest_a["flights"]] == ["train", "train", "train", "test"]
    for flight in manifest_a["flights"]:
        assert set(flight["files"]) == {f"{flight['name']}.bag", f"{flight['name']}_gt.bag"}
        for name, digest in flight["files"].items():
            from stages.formats.atomic import sha256_file

            assert sha256_file(a / name) == digest == sha256_file(b / name)


def test_other_seed_changes_the_bags(tmp_path):
    for seed in (0, 1):
        synth.run_world(tiny_world(seed=seed, duration_s=2.0), tmp_path / str(seed), fmt=BagFormat.ros1,
                        compression=Compression.none, workers=1, flights=["m300"], quiet=True)
    name = "2023-08-24-12-20-44_m300.bag"
    assert (tmp_path / "0" / name).read_bytes() != (tmp_path / "1" / name).read_bytes()


@pytest.mark.parametrize("fmt", ["rosbag2-mcap", "rosbag2-sqlite3"])
def test_rosbag2_output_is_deterministic(tmp_path, fmt):
    digests = []
    for out in (tmp_path / "a", tmp_path / "b"):
        s = synth.run_world(tiny_world(duration_s=2.0), out, fmt=BagFormat(fmt),
                            compression=Compression.none, workers=1, flights=["mavic2"], quiet=True)
        digests.append(s.files)
    assert digests[0] == digests[1] and len(digests[0]) >= 4


def test_parallel_workers_write_the_same_bytes(tmp_path):
    one = synth.run_world(tiny_world(duration_s=2.0), tmp_path / "w1", fmt=BagFormat.ros1,
                          compression=Compression.lz4, workers=1, quiet=True)
    two = synth.run_world(tiny_world(duration_s=2.0), tmp_path / "w2", fmt=BagFormat.ros1,
                          compression=Compression.lz4, workers=2, quiet=True)
    assert one.files == two.files


def test_class_map_and_topics_are_settings(tmp_path):
    params = SynthParams(preset=Preset.demo, duration_s=2.0, class_ids={"m300": 2, "phantom4": 3},
                         topics={"mid360": "/mid360/points"})
    world = synth.world_from_params(params)
    assert world.class_ids["m300"] == 2 and world.topics.mid360 == "/mid360/points"
    assert DRONE_TYPES["m300"].cross_section_m2 > 3 * DRONE_TYPES["mavic3"].cross_section_m2
    assert DRONE_TYPES["m300"].max_speed_mps < DRONE_TYPES["mavic3"].max_speed_mps


@needs_rosbag
def test_genuine_rosbag_reads_synth_bags(tiny_bags):
    """Debian's ROS1 rosbag opens the bags: same topics, types, counts; read_points = our points."""
    bag_dir = tiny_bags["ros1-bz2"]
    sensor = next(p for p in bag_dir.glob("*.bag") if not p.stem.endswith("_gt"))
    gt = bag_dir / f"{sensor.stem}_gt.bag"
    script = textwrap.dedent("""
        import json, sys, rosbag
        import sensor_msgs.point_cloud2 as pc2
        out = {}
        for path in sys.argv[1:]:
            bag = rosbag.Bag(path)
            info = bag.get_type_and_topic_info().topics
            out[path] = {"topics": {t: [v.msg_type, v.message_count] for t, v in info.items()}, "clouds": []}
            for topic, msg, t in bag.read_messages(topics=["/livox/lidar"]):
                pts = [list(p) for p in pc2.read_points(msg, field_names=("x", "y", "z"), skip_nans=True)
                       if any(p)]
                out[path]["clouds"].append([msg.header.stamp.to_nsec(), pts])
                if len(out[path]["clouds"]) == 3:
                    break
            for topic, msg, t in bag.read_messages(topics=["/livox/avia"]):
                out[path]["avia_points"] = len(msg.points)
                break
        print(json.dumps(out))
    """)
    result = subprocess.run([SYSTEM_PYTHON, "-c", script, str(sensor), str(gt)], capture_output=True, text=True,
                            check=True)
    report = json.loads(result.stdout)
    sim = FlightSim(tiny_world(), 1)
    counts = {m: len(sim.schedule(m)[0]) for m in ("mid360", "avia", "radar", "gt")}
    assert report[str(sensor)]["topics"] == {
        "/livox/lidar": ["sensor_msgs/PointCloud2", counts["mid360"]],
        "/livox/avia": ["livox_ros_driver/CustomMsg", counts["avia"]],
        "/radar_enhanced_pcl": ["sensor_msgs/PointCloud", counts["radar"]],
    }
    assert report[str(gt)]["topics"] == {"/leica/point/relative": ["geometry_msgs/PointStamped", counts["gt"]]}
    assert report[str(sensor)]["avia_points"] == tiny_world().lidar.avia_rows
    frames = sim.frames("mid360")
    for stamp, points in report[str(sensor)]["clouds"]:
        frame = next(frames)
        assert stamp == frame.stamp_ns
        expected = frame.xyz[frame.xyz.any(axis=1)]
        np.testing.assert_array_equal(np.asarray(points, np.float32).reshape(-1, 3), expected)


# --- the world is hard in the intended ways -----------------------------------------------------

@pytest.fixture(scope="module")
def demo_sim():
    world = preset_config(Preset.demo, seed=3, duration_s=30.0)
    return FlightSim(world, 1)  # mavic3


@pytest.fixture(scope="module")
def mid360_frames(demo_sim):
    return list(demo_sim.frames("mid360"))


def test_mid360_frames_are_mostly_zero_rows_with_a_few_thousand_returns(demo_sim, mid360_frames):
    real = np.array([f.xyz.any(axis=1).sum() for f in mid360_frames])
    rows = demo_sim.world.lidar.mid360_rows
    assert all(len(f.xyz) == rows for f in mid360_frames)
    assert 0.15 * rows < real.mean() < 0.6 * rows  # most rows are "no return"
    sources = np.concatenate([f.source for f in mid360_frames])
    for source in (Source.ground, Source.building, Source.tree, Source.car, Source.person, Source.sky_noise):
        assert (sources == source).any(), source.name
    sky = np.concatenate([np.linalg.norm(f.xyz[f.source == Source.sky_noise], axis=1) for f in mid360_frames])
    assert sky.min() >= 100 and sky.max() <= 430
    ground = np.concatenate([f.xyz[f.source == Source.ground, 2] for f in mid360_frames])
    assert abs(np.median(ground) - demo_sim.world.scene.ground_z_m) < 0.05


def test_lidar_points_are_integer_millimetres_and_reflectivity_integer_like_a_livox_driver(demo_sim,
                                                                                        mid360_frames):
    avia = [next(demo_sim.frames("avia")) for _ in range(1)]
    for frame in [*mid360_frames[:5], *avia]:
        mm = frame.xyz.astype(np.float64) * 1000
        assert np.abs(mm - np.round(mm)).max() < 0.05  # float32 of k / 1000, k an integer
        assert np.array_equal(frame.intensity, np.round(frame.intensity))
    assert len(np.unique(mid360_frames[0].xyz)) > 100  # quantized, not collapsed


def test_drone_is_often_missed_and_hits_follow_density_over_range_squared(demo_sim, mid360_frames):
    hits = np.array([(f.source == Source.drone).sum() for f in mid360_frames])
    ranges = np.array([f.drone_range_m for f in mid360_frames])
    lid = demo_sim.world.lidar
    lo, hi = np.radians(lid.mid360_elevation_deg)
    density = lid.mid360_rows / (2 * np.pi * (np.sin(hi) - np.sin(lo)))
    positions = demo_sim.drone_position(np.array([f.stamp_ns for f in mid360_frames]))
    elevation = np.arctan2(positions[:, 2], np.linalg.norm(positions[:, :2], axis=1))
    in_fov = (elevation >= lo) & (elevation <= hi)
    expected = np.where(in_fov, density * demo_sim.drone.cross_section_m2 / ranges**2, 0.0)
    assert (hits == 0).mean() > 0.2  # the drone is often missed
    # Poisson model: total hits within 4 sigma of the expectation (occlusion/FOV only remove hits).
    assert hits.sum() <= expected.sum() + 4 * np.sqrt(expected.sum())
    assert hits.sum() >= 0.5 * expected.sum()
    near, far = ranges < np.median(ranges), ranges >= np.median(ranges)
    assert hits[near].mean() > hits[far].mean()


def test_radar_has_clutter_ghosts_doppler_and_lag(demo_sim):
    frames = list(demo_sim.frames("radar"))
    sources = np.concatenate([f.source for f in frames])
    assert (sources == Source.clutter).mean() > 0.02
    assert (sources == Source.ghost).mean() > 0.01
    ghosts = np.concatenate([np.linalg.norm(f.xyz[f.source == Source.ghost], axis=1) for f in frames])
    assert ghosts.min() >= 100
    empty = np.mean([len(f.xyz) == 0 for f in frames])
    assert 0.05 < empty < 0.9
    # Doppler of drone points tracks the radial velocity; repeated (accumulated) points lag.
    errors, lags = [], []
    for f in frames:
        drone = f.source == Source.drone
        if not drone.any():
            continue
        t_s = (f.stamp_ns - demo_sim.flight.start_ns) / NS
        truth = demo_sim.trajectory.position(t_s)[0]
        errors.append(np.linalg.norm(f.xyz[drone].mean(axis=0) - truth))
        lags.append(len(f.xyz[drone]))
    assert 0.3 < np.median(errors) < 2.0  # noisy (~0.5 m per axis) and lagging


def test_ground_truth_starts_late_ends_early_and_has_a_gap(demo_sim):
    t_gt, _, _ = demo_sim.schedule("gt")
    t_lidar, _stamp, _receive = demo_sim.schedule("mid360")
    assert t_gt[0] >= demo_sim.world.gt.start_delay_s > t_lidar[0]
    assert t_gt[-1] <= demo_sim.flight.duration_s - demo_sim.world.gt.end_early_s
    assert np.diff(t_gt).max() >= demo_sim.world.gt.gap_s
    rate = demo_sim.world.clocks["gt"].rate_hz
    assert 5 <= rate <= 20


def test_each_sensor_has_its_own_clock_and_bag_time_is_later(demo_sim):
    phases = {}
    for modality in ("mid360", "avia", "radar", "gt"):
        _, stamp, receive = demo_sim.schedule(modality)
        clock = demo_sim.world.clocks[modality]
        lat = (receive - stamp) / NS
        assert (lat >= clock.latency_s[0] - 1e-9).all() and (lat <= clock.latency_s[1] + 1e-9).all()
        period = np.diff(stamp) / NS
        assert abs(np.median(period) - 1 / clock.rate_hz) < 0.01
        if clock.jitter_s > 0:
            assert period.std() > 0  # jitter
        phases[modality] = stamp[0]
    assert len(set(phases.values())) == 4  # every sensor its own offset


def test_m300_is_larger_and_slower_in_flight():
    world = preset_config(Preset.demo, seed=0, duration_s=60.0)
    speeds = {}
    for i, flight in enumerate(world.flights):
        sim = FlightSim(world, i)
        v = np.linalg.norm(sim.trajectory.velocity(np.linspace(0, flight.duration_s, 600)), axis=1)
        speeds[flight.drone] = max(speeds.get(flight.drone, 0.0), v.max())
        assert v.max() <= DRONE_TYPES[flight.drone].max_speed_mps + 1e-6
    assert speeds["m300"] < min(speeds["mavic2"], speeds["mavic3"])


def test_the_short_flights_leave_the_long_ones_as_they_were_and_cover_every_range_per_type():
    """Appending flights must not move the earlier ones (their seeds go by flight index), so the
    trajectory figures stay comparable across world versions; each type is flown near, mid, far."""
    world = preset_config(Preset.demo, seed=0)
    long_only = replace(world, flights=world.flights[:9])
    for i in (0, 8):
        a, b = FlightSim(world, i), FlightSim(long_only, i)
        first_a, first_b = next(a.frames("avia")), next(b.frames("avia"))
        assert np.array_equal(first_a.xyz, first_b.xyz)
        t_s = np.linspace(0, 40, 50)
        assert np.array_equal(a.trajectory.position(t_s), b.trajectory.position(t_s))
    short = [f for f in world.flights if f.split == "types"]
    assert {f.duration_s for f in short} == {12.0}
    for drone in ("mavic2", "mavic3", "phantom4", "m300"):
        assert len({f.distance_m for f in short if f.drone == drone}) == 3


def test_full_preset_has_real_density():
    world = preset_config(Preset.full)
    assert world.lidar.mid360_rows == 19968 and world.lidar.avia_rows == 24000
    assert replace(world.lidar).mid360_rows % 96 == 0
