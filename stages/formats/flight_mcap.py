"""`view`'s flight file: an MCAP of Foxglove messages (protobuf), one flight as each step saw it.

Written with the Foxglove SDK (`foxglove-sdk`, the `[view]` extra): Foxglove opens the file as it
is, with its 3D panel, plots and timeline. Everything is in the rig frame (`rig`), stamped with the
frame's stamp (log time = the frame's int64 ns):

| topic | message | what |
|---|---|---|
| `/lidar/avia` | PointCloud | the frame's Livox Avia points |
| `/lidar/mid360_kept` | PointCloud | the Mid-360 points of the clusters the LSTM kept |
| `/radar` | PointCloud | x, y, z, `age_s`, `doppler_mps` (NaN: unknown), rgba by age (red fresh, blue >= 1 s) |
| `/clusters` | SceneUpdate | the kept clusters' centroids, coloured by and labelled with the LSTM's drone probability |
| `/truth` | SceneUpdate | the recorded ground truth (no sphere on frames without it) |
| `/track/<method>` | SceneUpdate | position, +-2 sigma ellipsoid (where known), the last 2 s as a line |
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ConfigError
from stages.formats.atomic import atomic_path

FRAME_ID = "rig"
TRAIL_NS = 2_000_000_000  # a track's line: its last 2 s
AGE_FULL_S = 1.0  # radar colour: red when fresh, blue from this age on
TOPICS = ("/lidar/avia", "/lidar/mid360_kept", "/radar", "/clusters", "/truth")
TRACK_TOPIC = "/track/{method}"


@dataclass(frozen=True)
class FlightFrames:
    """One flight, frame by frame (arrays over its n frames, lists of per-frame arrays)."""

    stamps_ns: np.ndarray  # (n,) int64
    avia_m: list[np.ndarray]  # (k, 3) each
    mid360_kept_m: list[np.ndarray]
    radar_m: list[np.ndarray]
    radar_age_s: list[np.ndarray]
    radar_doppler_mps: list[np.ndarray]  # NaN where the radar gave none
    cluster_centroids_m: list[np.ndarray]
    cluster_probability: list[np.ndarray]
    truth_m: np.ndarray  # (n, 3), NaN where there is no ground truth
    tracks_m: dict[str, np.ndarray]  # method -> (n, 3)
    track_std_m: dict[str, np.ndarray]  # method -> (n, 3) its 1-sigma, NaN where it has none


def _foxglove() -> Any:
    try:
        import foxglove
    except ImportError as err:
        raise ConfigError("`view` needs the Foxglove SDK: pip install -e '.[view]'") from err
    return foxglove


def write_flight_mcap(path: Path, frames: FlightFrames) -> dict[str, int]:
    """Write the flight (atomically); returns the message count per topic."""
    foxglove = _foxglove()
    m, c = foxglove.messages, foxglove.channels
    counts: dict[str, int] = {}
    with atomic_path(path) as tmp:
        context = foxglove.Context()  # its own: nothing else logged reaches this file
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=context)
        clouds = {t: c.PointCloudChannel(t, context=context) for t in TOPICS[:3]}
        scenes = {t: c.SceneUpdateChannel(t, context=context) for t in TOPICS[3:]}
        tracks = {name: c.SceneUpdateChannel(TRACK_TOPIC.format(method=name), context=context)
                  for name in frames.tracks_m}

        def log(channel: Any, topic: str, message: Any, stamp_ns: int) -> None:
            channel.log(message, log_time=stamp_ns)
            counts[topic] = counts.get(topic, 0) + 1

        for i, stamp in enumerate(frames.stamps_ns.tolist()):
            when = m.Timestamp(sec=stamp // 1_000_000_000, nsec=stamp % 1_000_000_000)
            log(clouds["/lidar/avia"], "/lidar/avia", _cloud(m, when, frames.avia_m[i], {}), stamp)
            log(clouds["/lidar/mid360_kept"], "/lidar/mid360_kept", _cloud(m, when, frames.mid360_kept_m[i], {}), stamp)
            age = frames.radar_age_s[i]
            log(clouds["/radar"], "/radar", _cloud(m, when, frames.radar_m[i],
                                                   {"age_s": age, "doppler_mps": frames.radar_doppler_mps[i]},
                                                   rgba=_age_colours(age)), stamp)
            log(scenes["/clusters"], "/clusters", _clusters(m, when, frames.cluster_centroids_m[i],
                                                            frames.cluster_probability[i]), stamp)
            truth = frames.truth_m[i]
            log(scenes["/truth"], "/truth", _spheres(m, when, "truth", truth[None] if np.isfinite(truth).all()
                                                     else np.zeros((0, 3)), (0.1, 0.9, 0.2), 0.35), stamp)
            start = int(np.searchsorted(frames.stamps_ns, stamp - TRAIL_NS))
            for k, (name, track) in enumerate(frames.tracks_m.items()):
                colour = _palette(k)
                update = _spheres(m, when, name, track[i][None], colour, 0.3, trail=track[start : i + 1],
                                  sigma_m=frames.track_std_m[name][i])
                log(tracks[name], TRACK_TOPIC.format(method=name), update, stamp)
        writer.close()
    return counts


def _cloud(m: Any, when: Any, xyz: np.ndarray, extra: dict[str, np.ndarray], rgba: np.ndarray | None = None) -> Any:
    """A PointCloud of float32 x, y, z, the `extra` float32 fields, then uint8 r, g, b, a."""
    f32 = m.PackedElementFieldNumericType.Float32
    names = ["x", "y", "z", *extra]
    columns = [xyz[:, 0], xyz[:, 1], xyz[:, 2], *extra.values()]
    fields = [m.PackedElementField(name=n, offset=4 * k, type=f32) for k, n in enumerate(names)]
    dtype = [(n, "<f4") for n in names]
    if rgba is not None:
        u8 = m.PackedElementFieldNumericType.Uint8
        fields += [m.PackedElementField(name=n, offset=4 * len(names) + k, type=u8) for k, n in
                   enumerate(("red", "green", "blue", "alpha"))]
        dtype += [(n, "u1") for n in ("red", "green", "blue", "alpha")]
    packed = np.zeros(len(xyz), dtype=dtype)
    for n, values in zip(names, columns, strict=True):
        packed[n] = values
    if rgba is not None:
        for k, n in enumerate(("red", "green", "blue", "alpha")):
            packed[n] = rgba[:, k]
    return m.PointCloud(timestamp=when, frame_id=FRAME_ID, pose=_pose(m, np.zeros(3)),
                        point_stride=packed.dtype.itemsize, fields=fields, data=packed.tobytes())


def _age_colours(age_s: np.ndarray) -> np.ndarray:
    share = np.clip(np.nan_to_num(age_s, nan=0.0) / AGE_FULL_S, 0.0, 1.0)
    return np.stack([255 * (1 - share), np.full_like(share, 40), 255 * share, np.full_like(share, 255)],
                    axis=1).astype(np.uint8)


def _pose(m: Any, xyz: np.ndarray) -> Any:
    return m.Pose(position=m.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                  orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _spheres(m: Any, when: Any, entity: str, centres_m: np.ndarray, rgb: tuple[float, float, float], size_m: float,
             trail: np.ndarray | None = None, sigma_m: np.ndarray | None = None) -> Any:
    """Spheres at `centres_m`; with `sigma_m` (one centre) also its +-2 sigma ellipsoid, translucent."""
    colour = m.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=1.0)
    spheres = [m.SpherePrimitive(pose=_pose(m, p), size=m.Vector3(x=size_m, y=size_m, z=size_m), color=colour)
               for p in centres_m if np.isfinite(p).all()]
    if sigma_m is not None and spheres and np.isfinite(sigma_m).all():
        x, y, z = (4.0 * float(v) for v in sigma_m)  # diameters: +-2 sigma
        spheres.append(m.SpherePrimitive(pose=_pose(m, centres_m[0]), size=m.Vector3(x=x, y=y, z=z),
                                         color=m.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=0.25)))
    lines = []
    if trail is not None:
        trail = trail[np.isfinite(trail).all(axis=1)]
    if trail is not None and len(trail) > 1:
        lines = [m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, pose=_pose(m, np.zeros(3)), thickness=0.05,
                                 scale_invariant=False, points=[m.Point3(x=float(x), y=float(y), z=float(z))
                                                                for x, y, z in trail], color=colour)]
    return m.SceneUpdate(entities=[m.SceneEntity(timestamp=when, frame_id=FRAME_ID, id=entity, spheres=spheres,
                                                 lines=lines)])


def _clusters(m: Any, when: Any, centroids_m: np.ndarray, probability: np.ndarray) -> Any:
    spheres, texts = [], []
    for p, prob in zip(centroids_m, probability.tolist(), strict=True):
        colour = m.Color(r=1.0 - prob, g=prob, b=0.2, a=0.6)
        spheres.append(m.SpherePrimitive(pose=_pose(m, p), size=m.Vector3(x=0.5, y=0.5, z=0.5), color=colour))
        texts.append(m.TextPrimitive(pose=_pose(m, p + np.array([0.0, 0.0, 0.5])), billboard=True, font_size=14.0,
                                     scale_invariant=True, color=colour, text=f"drone {prob:.2f}"))
    return m.SceneUpdate(entities=[m.SceneEntity(timestamp=when, frame_id=FRAME_ID, id="clusters", spheres=spheres,
                                                 texts=texts)])


def _palette(k: int) -> tuple[float, float, float]:
    colours = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74), (0.55, 0.34, 0.29),
               (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
    return colours[k % len(colours)]


def read_flight_mcap(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """topic -> [(log time ns, the message as a dict)], decoded with the file's own protobuf schemas."""
    from google.protobuf import (
        descriptor_pb2,
        descriptor_pool,
        json_format,
        message_factory,
    )
    from mcap.reader import make_reader

    classes: dict[int, Any] = {}
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with path.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            if schema is None:
                continue
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            decoded = classes[schema.id].FromString(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, json_format.MessageToDict(decoded)))
    return out
