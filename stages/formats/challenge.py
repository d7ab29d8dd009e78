"""The UG2+ challenge layout: `<split>/<seqNNNN>/<modality>/<sec.usec>.npy` (reader and writer).

As the release lays it out (MMAUD.md): per frame one `.npy` named by ROS time with six decimals;
`lidar_360` and `livox_avia` (N, 3) float64 with their (0, 0, 0) "no return" rows, `radar_enhance_pcl`
(N, 3) float64 xyz only (an empty scan saved with shape (0,)), `ground_truth` (3,) float64 and
`class` (1,) int64 at each ground-truth time, both only under `train/`. No Doppler, intensity or
point times: a reader must not invent them. The camera folder (`Image`) is not written.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.recording.codec import Cloud, GroundTruthPoint, clean_cloud

FOLDERS = {"mid360": "lidar_360", "avia": "livox_avia", "radar": "radar_enhance_pcl", "gt": "ground_truth"}
CLASS_FOLDER = "class"
_STAMP = re.compile(r"^(\d+)\.(\d{6})\.npy$")


def is_challenge_sequence(path: Path) -> bool:
    return path.is_dir() and (path / FOLDERS["mid360"]).is_dir()


def find_sequences(path: Path) -> list[Path]:
    """A sequence folder, a split folder of sequences, or a root holding train/ and val/."""
    if is_challenge_sequence(path):
        return [path]
    found = []
    for child in sorted(p for p in path.iterdir() if p.is_dir()):
        if is_challenge_sequence(child):
            found.append(child)
        else:
            found.extend(sorted(g for g in child.iterdir() if is_challenge_sequence(g)) if child.is_dir() else [])
    return found


def sequence_name(path: Path) -> str:
    return f"{path.parent.name}-{path.name}"


def stamp_from_name(path: Path) -> int:
    """`1706255621.600227.npy` -> 1706255621600227000 ns, exactly (no float parsing)."""
    match = _STAMP.match(path.name)
    if not match:
        raise InputError(f"{path}: file name is not <seconds>.<6-digit microseconds>.npy")
    return int(match.group(1)) * 1_000_000_000 + int(match.group(2)) * 1_000


def _load(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except Exception as err:
        raise InputError(f"{path}: unreadable .npy ({type(err).__name__}: {err})") from err


def modality_files(sequence: Path, modality: str) -> list[Path]:
    folder = sequence / FOLDERS[modality]
    return sorted(folder.glob("*.npy")) if folder.is_dir() else []


def read_frames(sequence: Path, modality: str) -> Iterator[tuple[int, Cloud | GroundTruthPoint]]:
    """(stamp_ns, decoded frame) for one modality; zero rows and `(0,)` arrays are empty clouds."""
    for path in modality_files(sequence, modality):
        stamp_ns = stamp_from_name(path)
        array = _load(path)
        if modality == "gt":
            if array.shape != (3,):
                raise InputError(f"{path}: ground truth must have shape (3,), found {array.shape}")
            yield stamp_ns, GroundTruthPoint(stamp_ns, tuple(float(v) for v in array))  # type: ignore[arg-type]
            continue
        if array.size == 0:
            array = np.zeros((0, 3))
        if array.ndim != 2 or array.shape[1] != 3:
            raise InputError(f"{path}: {FOLDERS[modality]} frame must be (N, 3), found {array.shape}")
        yield stamp_ns, clean_cloud(stamp_ns, array, None, None)  # xyz only: no intensity, Doppler or times


def stamp_name(stamp_ns: int) -> str:
    """The file name of a frame: ROS time with exactly six decimals (microseconds, truncated)."""
    seconds, rest = divmod(int(stamp_ns), 1_000_000_000)
    return f"{seconds}.{rest // 1000:06d}.npy"


def microseconds(stamp_ns: np.ndarray | int) -> np.ndarray:
    """Stamps as the file names keep them (the reader gives these back)."""
    return np.asarray(stamp_ns, np.int64) // 1000 * 1000


def write_frame(sequence: Path, modality: str, stamp_ns: int, xyz_m: np.ndarray) -> None:
    """One frame of a cloud modality (every row, zero rows included) or the ground truth."""
    folder = sequence / FOLDERS[modality]
    folder.mkdir(parents=True, exist_ok=True)
    array = np.asarray(xyz_m, np.float64)
    if modality == "gt":
        array = array.reshape(3)
    elif len(array) == 0:
        array = np.zeros((0,))  # how the release saves an empty radar scan
    np.save(folder / stamp_name(stamp_ns), array)


def write_class(sequence: Path, stamp_ns: int, class_id: int) -> None:
    folder = sequence / CLASS_FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / stamp_name(stamp_ns), np.array([class_id], np.int64))


def class_id(sequence: Path) -> int | None:
    files = sorted((sequence / CLASS_FOLDER).glob("*.npy")) if (sequence / CLASS_FOLDER).is_dir() else []
    if not files:
        return None
    return int(np.asarray(_load(files[0])).reshape(-1)[0])
