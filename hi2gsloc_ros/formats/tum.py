"""TUM trajectory files: one pose per line, ``timestamp tx ty tz qx qy qz qw``.

The pose is the camera's pose in the map (camera-to-map, T_map_cam: its translation is the camera centre), the
convention of the TUM RGB-D benchmark and of evo. Note the TUM quaternion order (x, y, z, w), unlike the project's
(w, x, y, z). Stamps are written in seconds with nine decimals and parsed back to exact integer nanoseconds, so a
round trip never moves a stamp (float seconds would lose the nanoseconds of a 2020s epoch stamp).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hi2gsloc_ros.geometry.poses import make_pose, quat_to_rotmat, rotmat_to_quat


class TumError(ValueError):
    """A TUM file that cannot be parsed; the message names the file and line."""


def format_stamp_ns(stamp_ns: int) -> str:
    """Integer nanoseconds -> 'S.NNNNNNNNN' (exact)."""
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def parse_stamp_ns(text: str) -> int:
    """'S[.fraction]' or an exponent form -> integer nanoseconds (exact up to nine decimals)."""
    t = text.strip()
    if "e" in t.lower():  # exponent notation: exactness is lost anyway, go through float
        return int(round(float(t) * 1e9))
    neg = t.startswith("-")
    if neg or t.startswith("+"):
        t = t[1:]
    whole, _, frac = t.partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"not a timestamp: {text!r}")
    ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9])
    if len(frac) > 9 and int(frac[9]) >= 5:  # round the tenth decimal
        ns += 1
    return -ns if neg else ns


def tum_line(stamp_ns: int, T_map_cam: np.ndarray) -> str:
    T = np.asarray(T_map_cam, dtype=np.float64)
    w, x, y, z = rotmat_to_quat(T[:3, :3])
    tx, ty, tz = T[:3, 3]
    return f"{format_stamp_ns(stamp_ns)} {tx:.9f} {ty:.9f} {tz:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}"


def write_tum(path: str | Path, stamps_ns, poses_map_cam) -> Path:
    """Write camera-to-map poses [N, 4, 4] with their stamps (ns) to ``path``."""
    path = Path(path)
    stamps = list(stamps_ns)
    poses = list(poses_map_cam)
    if len(stamps) != len(poses):
        raise ValueError(f"write_tum: {len(stamps)} stamps but {len(poses)} poses")
    with path.open("w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw  (camera optical frame pose in map, camera-to-map)\n")
        for s, T in zip(stamps, poses):
            f.write(tum_line(s, T) + "\n")
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """-> (stamps_ns [N] int64, poses_map_cam [N, 4, 4]). Blank lines and '#' comments are skipped; commas are
    accepted as separators too (some tools write CSV-like TUM)."""
    path = Path(path)
    if not path.is_file():
        raise TumError(f"TUM file {path} does not exist")
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise TumError(f"{path}:{lineno}: expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            stamp = parse_stamp_ns(parts[0])
            tx, ty, tz, qx, qy, qz, qw = (float(p) for p in parts[1:])
            R = quat_to_rotmat(np.array([qw, qx, qy, qz]))
        except ValueError as e:
            raise TumError(f"{path}:{lineno}: {e}") from None
        if not all(np.isfinite([tx, ty, tz])):
            raise TumError(f"{path}:{lineno}: translation must be finite")
        stamps.append(stamp)
        poses.append(make_pose(R, np.array([tx, ty, tz])))
    return np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)
