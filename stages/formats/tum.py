"""TUM trajectories: `stamp tx ty tz qx qy qz qw` per line, the format `evo` (evo_ape, evo_traj) reads.

Positions only: the rotation is the identity (the pipeline estimates no attitude). Stamps are
ROS seconds with nine decimals (the int64 ns exactly), coordinates Python's shortest repr (the
float64 exactly), so evo's APE on these files is the pipeline's own error, not a rounding of it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from stages.formats.atomic import write_bytes_atomic

TUM_SUFFIX = ".tum"
TRUTH_NAME = "truth"  # score's recorded ground truth beside the methods' files
_IDENTITY = "0 0 0 1"


def tum_text(stamps_ns: np.ndarray, position_m: np.ndarray) -> str:
    """The file's text; frames without a finite position are left out (TUM has no missing value)."""
    finite = np.isfinite(position_m).all(axis=1)
    lines = []
    for stamp, (x, y, z) in zip(np.asarray(stamps_ns, np.int64)[finite], position_m[finite], strict=True):
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        lines.append(f"{sec}.{nsec:09d} {float(x)!r} {float(y)!r} {float(z)!r} {_IDENTITY}\n")
    return "".join(lines)


def write_tum(path: Path, stamps_ns: np.ndarray, position_m: np.ndarray) -> None:
    write_bytes_atomic(path, tum_text(stamps_ns, np.asarray(position_m, np.float64)).encode())


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps int64 ns, positions (n, 3)) of a TUM file (ours or any other tool's)."""
    stamps, positions = [], []
    try:
        text = path.read_text()
    except OSError as err:
        raise FormatError(f"{path}: cannot read the TUM trajectory ({err})") from err
    for k, line in enumerate(text.splitlines()):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            sec, _, frac = fields[0].partition(".")
            stamps.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
            positions.append([float(v) for v in fields[1:4]])
        except (ValueError, IndexError) as err:
            raise FormatError(f"{path}: line {k + 1} is not `stamp tx ty tz qx qy qz qw`") from err
    return np.array(stamps, np.int64), np.array(positions, np.float64).reshape(-1, 3)


def method_file(tum_dir: Path, sequence: str, method: str) -> Path:
    """`<tum_dir>/<sequence>/<method>.tum`, a method's `variant:post` written `variant.post`."""
    return tum_dir / sequence / f"{method.replace(':', '.')}{TUM_SUFFIX}"
