"""synth: determinism on any CPU, the manifest, genuine-rosbag interop, the challenge layout, and
that the world is MMAUD as the real data shows it (known answers, MMAUD.md)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import BagFormat, Compression, Preset, SynthParams
from pipeline.errors import ConfigError
from pipeline.synth import exactmath as xm
from pipeline.synth.airframe import directions_to_body, intersect, to_body
from pipeline.synth.config import DRONE_TYPES, REAL_V1_DYNAMICS, SHORT_DRAWS, FlightConfig, SceneConfig, preset_config
from pipeline.synth.flight import Pattern
from pipeline.synth.scene import Reach, mover_boxes, raycast, reaches
from pipeline.synth.stats import whole_flight_statistics
from pipeline.synth.world import NS, FlightSim, Source
from stages import synth
from stages.kernels import NATIVE_SWITCH
from tests.conftest import RESTRICTED_ISA, SYSTEM_PYTHON, child_env, needs_rosbag, tiny_world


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
    assert DRONE_TYPES["m300"].airframe.bounding_radius_m > 2 * DRONE_TYPES["mavic3"].airframe.bounding_radius_m
    assert DRONE_TYPES["m300"].dynamics.max_speed_mps < DRONE_TYPES["mavic3"].dynamics.max_speed_mps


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


# --- the scene and the LiDARs' frames ------------------------------------------------------------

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


def test_raycast_culling_by_sector_and_band_changes_no_range(demo_sim):
    """Every ray tested against every primitive gives the same ranges and hits, to the bit, as the
    culled cast: the demo scene with its movers, and primitives that wrap the pseudo-angle's 0,
    stand over the sensor or around it."""
    g = demo_sim.scene.ground_z_m
    demo = np.concatenate([demo_sim.scene.boxes, mover_boxes(demo_sim.scene, demo_sim.world.scene, 7.0)])
    odd_boxes = np.array([[[6.0, -1.0, g], [8.0, 1.0, 2.0]],  # across +x: its sector wraps 0
                          [[-1.0, -1.0, 3.0], [1.0, 1.0, 4.0]],  # a roof over the sensor
                          [[-9.0, -9.0, g], [9.0, 9.0, g + 0.5]]])  # a slab around it
    odd_spheres = np.array([[10.0, 0.0, 1.0, 2.0], [0.3, 0.2, 0.0, 1.0], [0.5, 0.0, 5.0, 1.0]])
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(20000, 3))
    dirs = np.concatenate([dirs / xm.norm3(dirs)[:, None], np.eye(3), -np.eye(3)])
    for boxes, spheres in ((demo, demo_sim.scene.spheres), (odd_boxes, odd_spheres)):
        culled = raycast(dirs, boxes, spheres, g)
        every_ray = [Reach((-np.inf, np.inf), None, r.blind) for r in reaches(boxes, spheres)]
        unculled = raycast(dirs, boxes, spheres, g, every_ray)
        assert (culled[1] > 0).sum() > 100  # rays do meet the primitives
        np.testing.assert_array_equal(culled[0], unculled[0])
        np.testing.assert_array_equal(culled[1], unculled[1])


def test_lidar_points_are_integer_millimetres_and_reflectivity_integer_like_a_livox_driver(demo_sim,
                                                                                        mid360_frames):
    avia = [next(demo_sim.frames("avia")) for _ in range(1)]
    for frame in [*mid360_frames[:5], *avia]:
        mm = frame.xyz.astype(np.float64) * 1000
        assert np.abs(mm - np.round(mm)).max() < 0.05  # float32 of k / 1000, k an integer
        assert np.array_equal(frame.intensity, np.round(frame.intensity))
    assert len(np.unique(mid360_frames[0].xyz)) > 100  # quantized, not collapsed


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


@pytest.mark.parametrize("preset", list(Preset))
def test_every_preset_writes_the_sensors_real_rows(preset):
    world = preset_config(preset)
    assert world.lidar.mid360_rows == 19968 and world.lidar.avia_rows == 24000
    assert replace(world.lidar).mid360_rows % 96 == 0


@pytest.mark.parametrize("drone", ["phantom4", "mavic3"])
def test_a_close_hover_of_a_small_type_puts_as_many_mid360_points_on_it_as_the_real_val_seq1(drone):
    """MMAUD.md: in the real challenge val seq1 the Mid-360 puts 20-50 points within 0.5 m of the
    drone at 2.0-2.6 m; the challenge preset's close hover of a small type at 2.0-2.7 m does too."""
    world = preset_config(Preset.challenge)
    index = next(i for i, f in enumerate(world.flights) if f.drone == drone and f.pattern == Pattern.close_hover)
    counts = [int((f.source == Source.drone).sum()) for f in FlightSim(world, index).frames("mid360")
              if 2.0 <= f.drone_range_m <= 2.7]
    assert len(counts) >= 20
    assert 20 <= np.median(counts) <= 50


def test_the_visibility_report_counts_the_worlds_own_drone_returns(tmp_path):
    """`synth --report`: per test flight, the share of frames each LiDAR sees the drone; a
    close hover at a few metres is seen on nearly every Mid-360 frame, and `either` (the Mid-360
    frame or the Avia frame nearest it) is at least the Mid-360 alone."""
    params = SynthParams(preset=Preset.demo, duration_s=3.0, short_draws=0, workers=1)
    lines = synth.visibility_report(params, quiet=True)
    rows = [line.split("|")[1:-1] for line in lines if line.startswith("| 2023")]
    assert len(rows) == 9  # the nine M300 test flights
    shares = {name.strip(): [float(v) for v in values[:3]] for name, *values in rows}
    for mid360, avia, either in shares.values():
        assert 0.0 <= mid360 <= 1.0 and 0.0 <= avia <= 1.0 and mid360 <= either <= 1.0
    close = [v for name, v in shares.items() if name.endswith("14-10-55_m300") or name.endswith("16-57-30_m300")]
    assert len(close) == 2 and all(v[0] >= 0.9 for v in close)
    assert "**pooled**" in lines[-1]


def test_the_short_flights_fly_every_type_near_mid_and_far_in_every_draw():
    world = preset_config(Preset.demo, seed=0)
    short = [f for f in world.flights if f.split == "types"]
    assert len(short) == 12 * SHORT_DRAWS and {f.duration_s for f in short} == {12.0}
    assert len({f.name for f in short}) == len(short)
    for draw in range(SHORT_DRAWS):
        flights = short[12 * draw: 12 * (draw + 1)]
        for drone in ("mavic2", "mavic3", "phantom4", "m300"):
            assert {f.pattern for f in flights if f.drone == drone} == {Pattern.close_hover, Pattern.rooftop,
                                                                         Pattern.carpark}
    # the passes of each draw are cut from another part of the pattern
    assert len({f.window for f in short if f.pattern == Pattern.rooftop}) == SHORT_DRAWS
    # the first draw is the twelve flights the demo always had (same names, same seeds)
    assert [f.name for f in preset_config(Preset.demo, seed=0, short_draws=1).flights] == \
        [f.name for f in world.flights[: len(world.flights) - 12 * (SHORT_DRAWS - 1)]]
    with pytest.raises(ConfigError, match=r"synth\.short_draws"):
        preset_config(Preset.demo, short_draws=SHORT_DRAWS + 1)


# --- the same bytes on any CPU -------------------------------------------------------------------

# Under RESTRICTED_ISA numpy's own exp, log, sin and arctan2 give other bits on this machine (the
# control below); the world must not.
_SYNTH_DIGEST = """
import hashlib, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from tests.conftest import tiny_world
from pipeline.config import BagFormat, Compression
from stages import synth
out = Path(sys.argv[2])
synth.run_world(tiny_world(duration_s=1.5), out, fmt=BagFormat.ros1, compression=Compression.none, workers=1,
                quiet=True)
for path in sorted(p for p in out.rglob("*") if p.is_file()):
    print(path.relative_to(out), hashlib.sha256(path.read_bytes()).hexdigest())
"""
_NUMPY_CONTROL = ("import hashlib, numpy as np; x = np.linspace(-50, 50, 100001); "
                  "print(hashlib.sha256((np.exp(x / 10) + np.log(x * x + 1) + np.sin(x)).tobytes()).hexdigest())")


def test_synth_writes_the_same_bytes_under_a_restricted_instruction_set(tmp_path):
    repo = str(Path(__file__).resolve().parents[1])
    runs = {}
    # natively: the stages' portable kernels lifted, so numpy dispatches to all this CPU has
    for name, env in (("native", {NATIVE_SWITCH: "1"}), ("restricted", RESTRICTED_ISA)):
        result = subprocess.run([sys.executable, "-c", _SYNTH_DIGEST, repo, str(tmp_path / name)], check=True,
                                capture_output=True, text=True, env=child_env(env), cwd=repo)
        runs[name] = result.stdout
    assert runs["native"] == runs["restricted"] and runs["native"].count(".bag") == 8
    controls = {subprocess.run([sys.executable, "-c", _NUMPY_CONTROL], check=True, capture_output=True, text=True,
                               env=child_env(env)).stdout for env in ({}, RESTRICTED_ISA)}
    assert len(controls) == 2, "the restriction changes nothing here: the test above would prove nothing"


def test_exact_functions_match_numpys_to_the_last_few_bits():
    x = np.random.default_rng(0).uniform(-60, 60, 20000)
    sin, cos = xm.sin_cos(x)
    assert np.abs(sin - np.sin(x)).max() < 1e-14 and np.abs(cos - np.cos(x)).max() < 1e-14
    y = np.abs(x) + 1e-3
    assert np.abs(xm.log(y) - np.log(y)).max() < 1e-14
    assert np.abs(xm.exp(x / 10) / np.exp(x / 10) - 1).max() < 1e-14
    order = np.argsort(xm.pseudo_angle(x[:-1], x[1:]), kind="stable")
    assert np.array_equal(order, np.argsort(np.mod(np.arctan2(x[1:], x[:-1]), 2 * np.pi), kind="stable"))


# --- flights as MMAUD's V1 flights fly ------------------------------------------------------------


@pytest.mark.parametrize("drone", sorted(REAL_V1_DYNAMICS))
def test_whole_flights_have_the_dynamics_of_real_v1_flights(drone):
    """Speed, acceleration, hover share, range and height of whole rooftop flights, computed as
    MMAUD.md computed them on the real V1 ground truth, against that type's real figures; the
    ranges and heights against the span of all five real flights (the pilots flew one pattern)."""
    ours = whole_flight_statistics(DRONE_TYPES[drone].dynamics, SceneConfig().ground_z_m, seed=0, flights=5)
    real = REAL_V1_DYNAMICS[drone]
    assert abs(ours.speed_median_mps - real.speed_median_mps) <= 0.15
    assert abs(ours.speed_p90_mps - real.speed_p90_mps) <= 0.35
    assert abs(ours.speed_max_mps - real.speed_max_mps) <= 1.0
    assert abs(ours.accel_median_mps2 - real.accel_median_mps2) <= 0.1
    assert abs(ours.accel_p90_mps2 - real.accel_p90_mps2) <= 0.6  # ours is lower: see docs/WORLD.md
    assert abs(ours.accel_p99_mps2 - real.accel_p99_mps2) <= 0.4
    assert abs(ours.hover_share - real.hover_share) <= 0.06
    every = list(REAL_V1_DYNAMICS.values())
    for name, slack in (("range_min_m", 0.5), ("range_median_m", 1.0), ("range_p90_m", 1.0), ("range_max_m", 1.0),
                        ("height_median_m", 0.5), ("height_max_m", 0.5)):
        values = [getattr(r, name) for r in every]
        assert min(values) - slack <= getattr(ours, name) <= max(values) + slack, name


def test_a_rooftop_flight_takes_off_passes_at_three_tiers_and_lands():
    sim = FlightSim(preset_config(Preset.demo), 3)  # an M300
    plan = sim.plan
    t = np.arange(0, plan.duration_s, 0.5)
    p = plan.position(t)
    ground = sim.world.scene.ground_z_m
    assert abs(p[0, 2] - ground) < 0.2 and abs(p[-1, 2] - ground) < 0.2  # on the ground at both ends
    assert 9.0 < float(np.hypot(*p[0, :2])) < 14.0  # take-off about 12 m from the rig
    heights = p[:, 2] - ground
    for lo, hi in ((3.0, 4.0), (8.0, 9.5), (17.5, 19.5)):
        assert ((heights > lo - 0.3) & (heights < hi + 0.3)).mean() > 0.05  # time spent at each tier
    assert float(np.min(xm.norm3(p))) < 5.5  # one pass within ~5 m of the rig


# --- LiDAR returns from the airframe's surface ----------------------------------------------------


def _hits(airframe, centre, rays=300_000, seed=0, heading=(1.0, 0.0)):
    """Dense beams from the rig around the direction of `centre`: their first hits, and the solid
    angle the beams cover (so the hit count gives the airframe's projected area)."""
    rng = np.random.default_rng(seed)
    u = centre / np.linalg.norm(centre)
    g = rng.normal(size=(rays, 3))
    g -= (g @ u)[:, None] * u
    g /= np.linalg.norm(g, axis=1)[:, None]
    half = 0.07
    angle = np.sqrt(rng.uniform(0, 1, rays)) * half
    d = np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * g
    nose = np.asarray(heading)
    t = intersect(airframe, to_body(np.zeros((rays, 3)), np.tile(centre, (rays, 1)), nose),
                  directions_to_body(d, nose), rng)
    hit = np.isfinite(t)
    return d[hit] * t[hit, None], np.pi * half**2, rays


def test_an_m300_at_10_m_returns_from_its_near_surface():
    """The issue's known answer: seen from the side (as the Mid-360 sees a drone near its height),
    the centroid of an M300's hits lies 0.1-0.3 m nearer the sensor than its body centre, whichever
    way its nose points (the centre itself is hit by no beam)."""
    for elevation in (0.05, 0.2):
        centre = 10.0 * np.array([np.cos(elevation), 0.0, np.sin(elevation)])
        bias = [10.0 - float(np.linalg.norm(_hits(DRONE_TYPES["m300"].airframe, centre, heading=(np.cos(a),
                                                                                             np.sin(a)))[0]
                                            .mean(axis=0))) for a in (0.0, 0.5, 1.0, 1.5)]
        assert 0.1 <= np.mean(bias) <= 0.3 and min(bias) > 0.05


def test_hits_follow_beam_density_times_projected_area_over_range_squared():
    """At Mid-360 density, the expected hits on a Mavic 3 are density x projected area / r^2: the
    demo flight's frames that see the drone hold about that many, and it is often missed."""
    area = {}
    for r in (5.0, 10.0):
        points, solid, rays = _hits(DRONE_TYPES["mavic3"].airframe, np.array([r, 0.0, 1.0]))
        area[r] = len(points) / rays * solid * r * r
    assert 0.02 < area[5.0] < 0.06 and abs(area[5.0] - area[10.0]) < 0.01  # an area: range-free
    world = preset_config(Preset.demo, seed=3, duration_s=20.0)
    sim = FlightSim(world, 1)
    lid = world.lidar
    lo, hi = np.radians(lid.mid360_elevation_deg)
    density = lid.mid360_rows / (2 * np.pi * (np.sin(hi) - np.sin(lo)))
    frames = list(sim.frames("mid360"))
    hits = np.array([(f.source == Source.drone).sum() for f in frames])
    ranges = np.array([f.drone_range_m for f in frames])
    expected = density * area[5.0] / ranges**2
    assert (hits == 0).mean() > 0.2  # often missed
    assert hits.sum() <= expected.sum() + 4 * np.sqrt(expected.sum())  # occlusion and the FOV only remove
    assert hits.sum() >= 0.4 * expected.sum()


def test_hits_of_one_frame_span_the_scan_and_sit_on_the_moving_body():
    world = replace(preset_config(Preset.demo), flights=(FlightConfig("2023-08-24-11-31-05_mavic3", "m300", "train",
                                                                     4.0, 0, Pattern.close_hover),))
    sim = FlightSim(world, 0)
    checked = 0
    for frame in sim.frames("mid360"):
        drone = frame.source == Source.drone
        if drone.sum() < 5:
            continue
        offsets = frame.time_offset_ns[drone]
        assert offsets.min() >= 0 and offsets.max() < world.lidar.scan_s * NS
        assert offsets.max() - offsets.min() > 0.2 * world.lidar.scan_s * NS  # spread over the scan
        body = sim.body_state((frame.stamp_ns + offsets) / NS - sim.flight.start_ns / NS)[0]
        distance = np.linalg.norm(frame.xyz[drone] - body, axis=1)
        assert distance.max() <= DRONE_TYPES["m300"].airframe.bounding_radius_m + 0.1
        checked += 1
    assert checked > 10


def test_ground_truth_is_the_prism_not_the_body_centre():
    sim = FlightSim(preset_config(Preset.demo, duration_s=10.0), 3)
    prism = np.asarray(DRONE_TYPES["m300"].airframe.prism_m)
    for frame in list(sim.frames("gt"))[:40]:
        t_s = (frame.stamp_ns - sim.flight.start_ns) / NS
        offset = frame.xyz[0].astype(np.float64) - sim.body_state(t_s)[0][0]
        assert np.linalg.norm(offset[:2] - (sim.plan.heading[0] * prism[0], sim.plan.heading[1] * prism[0])) < 0.03
        assert abs(offset[2] - prism[2]) < 0.03  # 14 cm above the body centre, Leica noise < 1 cm


# --- the radar as the challenge files show it -----------------------------------------------------


@pytest.fixture(scope="module")
def radar_frames():
    world = preset_config(Preset.demo, seed=3, duration_s=40.0)
    sim = FlightSim(world, 8)  # an M300 carpark flight with two stationary episodes
    return sim, list(sim.frames("radar"))


def test_radar_is_sparse_with_clutter_ghosts_and_jittered_repeats(radar_frames):
    _, frames = radar_frames
    sources = np.concatenate([f.source for f in frames])
    assert (sources == Source.clutter).any() and (sources == Source.ghost).any()
    ghosts = np.concatenate([np.linalg.norm(f.xyz[f.source == Source.ghost], axis=1) for f in frames])
    assert ghosts.min() >= 100
    assert np.mean([len(f.xyz) == 0 for f in frames]) > 0.3  # many scans are empty (85 % in the challenge)
    points = np.concatenate([f.xyz for f in frames])
    assert len(np.unique(points, axis=0)) == len(points)  # repeats are jittered, never exact copies


def test_a_stationary_cluster_sits_near_the_rig_for_seconds(radar_frames):
    sim, frames = radar_frames
    (episode, *_) = sim.stationary
    inside = [f for f in frames if episode.start_s <= (f.stamp_ns - sim.flight.start_ns) / NS < episode.end_s]
    near = [f.xyz[(f.source == Source.stationary) & (np.linalg.norm(f.xyz - episode.centre_m, axis=1) < 1.0)]
            for f in inside]  # (another episode may overlap it)
    shown = [pts for pts in near if len(pts)]
    assert len(shown) >= 0.4 * len(inside) and 2.0 <= episode.end_s - episode.start_s <= 4.0
    assert 1.5 <= float(np.hypot(*episode.centre_m[:2])) <= 3.0
    assert 8 <= np.median([len(pts) for pts in shown]) <= 20  # ~16 points a scan, repeats included
    for pts in shown:
        assert np.median(np.abs(pts - episode.centre_m)) < 0.2  # spread 0.06-0.10 m per axis


def test_drone_doppler_is_the_radial_velocity(radar_frames):
    sim, frames = radar_frames
    errors = []
    for f in frames:
        drone = f.source == Source.drone
        if drone.any():
            t_s = (f.stamp_ns - sim.flight.start_ns) / NS
            velocity = sim.body_state(t_s)[1][0]
            u = f.xyz[drone] / np.linalg.norm(f.xyz[drone], axis=1)[:, None]
            errors += list(np.abs(f.doppler[drone] - u @ velocity))
    assert errors and np.median(errors) < 0.3


