"""Readers for raw lidar recordings: KITTI odometry, MulRan, and a generic folder + pose CSV.

A reader turns a recording into a `Recording`: the time-ordered scans' timestamps (seconds),
file paths and 4 x 4 sensor-to-world poses, checked up front, while the point clouds stay on disk
until `Recording.load(path)` reads one as (N, 4) float32 x, y, z, intensity. Memory therefore
grows with the number of scans (a pose each), never with their points.

Every file that is not what it claims to be raises `DataFormatError` naming it; scans a reader
leaves out on purpose (MulRan scans without a pose close enough in time) are counted in
`Recording.skipped` by reason. The planar frame: `northing = pose[1, 3]`, `easting = pose[0, 3]`
(the world frame's y and x axes, as in the world generator and MulRan's UTM poses); see
`docs/prepare.md`.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ualpr.data.formats import MAX_ARRAY_BYTES, MAX_COORDINATE_M, parse_int64, read_npy
from ualpr.errors import DataFormatError
from ualpr.fileio import read_regular_file, read_text_checked, regular_file_size

RawFormat = Literal["kitti", "mulran", "generic"]
FORMATS: tuple[str, ...] = ("kitti", "mulran", "generic")
SCAN_SUFFIXES = (".bin", ".npy", ".pcd")
MAX_SECONDS = 9e9  # timestamps in seconds; nanoseconds of larger ones overflow int64


# --------------------------------------------------------------------------- recordings
@dataclass(frozen=True)
class RawScan:
    """One raw scan: where it is in the recording, when (s), its file, its sensor-to-world pose."""

    index: int
    timestamp: float
    path: Path
    pose: np.ndarray  # (4, 4) float64

    @property
    def northing(self) -> float:
        return float(self.pose[1, 3])

    @property
    def easting(self) -> float:
        return float(self.pose[0, 3])


@dataclass
class Recording:
    """A recording's scans in time order; points are read one scan at a time by `load`."""

    name: str
    root: Path
    format: str
    timestamps: np.ndarray  # (n,) float64 seconds, strictly increasing
    paths: list[Path]
    poses: np.ndarray  # (n, 4, 4) float64
    skipped: Counter = field(default_factory=Counter)  # scans left out by the reader, per reason
    loader: Callable[[Path], np.ndarray] = field(default=None, repr=False)  # type: ignore[assignment]

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self) -> Iterator[RawScan]:
        for i, path in enumerate(self.paths):
            yield RawScan(i, float(self.timestamps[i]), path, self.poses[i])

    def load(self, path: str | Path) -> np.ndarray:
        """The scan at `path` as (N, 4) float32 x, y, z, intensity, exactly as stored."""
        return (self.loader or load_scan)(Path(path))

    def positions(self) -> np.ndarray:
        """(n, 2) planar positions as (northing, easting) = (pose y, pose x)."""
        return planar_positions(self.poses)


def planar_positions(poses: np.ndarray) -> np.ndarray:
    """(n, 2) (northing, easting) of (n, 4, 4) poses: northing = world y, easting = world x."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    return np.stack([poses[:, 1, 3], poses[:, 0, 3]], axis=1)


def _checked(name: str, root: Path, fmt: str, times: np.ndarray, paths: list[Path],
             poses: np.ndarray, skipped: Counter, time_source: Path) -> Recording:
    times = np.asarray(times, np.float64)
    if len(paths) == 0:
        raise DataFormatError(f"{root}: no scans with poses found")
    if not np.isfinite(times).all():
        raise DataFormatError(f"{time_source}: NaN or infinite timestamps")
    bad = np.flatnonzero(np.diff(times) <= 0)
    if len(bad):
        i = int(bad[0])
        raise DataFormatError(
            f"{time_source}: timestamps out of order: {paths[i + 1].name} at "
            f"{float(times[i + 1])!r} s does not come after {paths[i].name} at "
            f"{float(times[i])!r} s"
        )
    return Recording(name, root, fmt, times, paths, poses, skipped, load_scan)


# --------------------------------------------------------------------------- point files
def load_scan(path: str | Path) -> np.ndarray:
    """A raw scan file as (N, 4) float32 x, y, z, intensity (0 when the file has none).

    `.bin`: headerless float32 N x 4 (KITTI / MulRan); `.npy`: N x 3 or N x >=4 float array;
    `.pcd`: ascii or binary PCD with fields x y z [intensity]. NaN or infinite points are returned
    as stored: the preprocessing drops and counts them.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return load_bin(path)
    if suffix == ".npy":
        return load_npy(path)
    if suffix == ".pcd":
        return load_pcd(path)
    raise DataFormatError(f"{path}: unknown scan format (expected .bin, .npy or .pcd)")


def load_bin(path: str | Path) -> np.ndarray:
    """KITTI / MulRan `.bin`: little-endian float32 x, y, z, intensity, 16 bytes a point."""
    path = Path(path)
    size = regular_file_size(path, "scan file", MAX_ARRAY_BYTES)
    if size % 16:
        raise DataFormatError(
            f"{path}: {size} bytes is not a multiple of 16 (float32 x, y, z, intensity per "
            "point); the file is truncated or not a KITTI/MulRan scan"
        )
    data = read_regular_file(path, MAX_ARRAY_BYTES, "scan file", exact=size)
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)


def load_npy(path: str | Path) -> np.ndarray:
    """`.npy` float array N x 3 (intensity 0) or N x >=4 (the first four columns)."""
    path = Path(path)
    a = read_npy(path, "scan file", kinds="biuf")
    if a.ndim != 2 or a.shape[1] < 3:
        raise DataFormatError(f"{path}: expected an N x 3 or N x 4 array, found {a.shape}")
    out = np.zeros((a.shape[0], 4), np.float32)
    out[:, : min(4, a.shape[1])] = a[:, :4]
    return out


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_INTENSITY_FIELDS = ("intensity", "reflectance", "remission", "i")


_PCD_HEADER_BYTES = 1 << 20


def load_pcd(path: str | Path) -> np.ndarray:
    """PCD v0.7 (ascii or binary): fields x, y, z and, when present, intensity (or reflectance).

    The header's counts are checked against the file's size before anything is allocated."""
    path = Path(path)
    data = read_regular_file(path, MAX_ARRAY_BYTES, "scan file")
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos, _PCD_HEADER_BYTES)
        if end < 0:
            raise DataFormatError(f"{path}: PCD header has no DATA line")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    shown = _clip(" ".join(f"{k} {' '.join(v)}" for k, v in header.items()), 200)
    try:
        fields = header["FIELDS"]
        n = len(fields)
        sizes = [_pcd_int(s) for s in header.get("SIZE", ["4"] * n)]
        types = header.get("TYPE", ["F"] * n)
        counts = [_pcd_int(c) for c in header.get("COUNT", ["1"] * n)]
        width = _pcd_int(header.get("WIDTH", ["0"])[0])
        height = _pcd_int(header.get("HEIGHT", ["1"])[0])
        points = _pcd_int(header.get("POINTS", [str(width * height)])[0])
        kind = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError):
        raise DataFormatError(f"{path}: malformed PCD header ({shown})") from None
    if not (len(sizes) == len(types) == len(counts) == n) or n == 0:
        raise DataFormatError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT differ in length")
    if not {"x", "y", "z"} <= set(fields):
        raise DataFormatError(f"{path}: PCD has no x, y, z fields (fields {_clip(str(fields))})")
    if min(counts) < 1:
        raise DataFormatError(f"{path}: PCD COUNT values must be >= 1")
    intensity = next((f for f in _INTENSITY_FIELDS if f in fields), None)
    remaining = len(data) - pos
    if kind == "ascii":
        width_cols = sum(counts)
        if points * width_cols > remaining:  # every value takes at least one byte
            raise DataFormatError(f"{path}: PCD ascii data has {remaining} bytes, header "
                                  f"promises {points} points x {width_cols}; truncated")
        text = data[pos:].decode("ascii", errors="replace")
        try:
            values = np.array(text.split(), dtype=np.float64)
        except ValueError:
            raise DataFormatError(f"{path}: PCD ascii data holds non-numbers") from None
        if values.size < points * width_cols:
            raise DataFormatError(f"{path}: PCD ascii data has {values.size} values, header "
                                  f"promises {points} points x {width_cols}; truncated")
        table = values[: points * width_cols].reshape(points, width_cols)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        out = np.zeros((points, 4), np.float32)
        for col, name in enumerate(("x", "y", "z", intensity)):
            if name is not None:
                out[:, col] = table[:, offsets[fields.index(name)]]
        return out
    if kind != "binary":
        raise DataFormatError(f"{path}: PCD DATA {_clip(kind)} is not supported (ascii or "
                              "binary; convert binary_compressed files with "
                              "pcl_convert_pcd_ascii_binary)")
    dtype_fields = []
    for k, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts)):
        code = _PCD_TYPES.get((typ.upper(), size))
        if code is None:
            raise DataFormatError(
                f"{path}: PCD field {_clip(name)} has unsupported TYPE {_clip(typ)} SIZE {size}"
            )
        dtype_fields.append((f"{name}__{k}", "<" + code, (count,) if count > 1 else ()))
    itemsize = sum(size * count for size, count in zip(sizes, counts))
    if points * itemsize > remaining:
        raise DataFormatError(f"{path}: PCD binary data has {remaining} bytes, header "
                              f"promises {points} points x {itemsize} bytes; truncated")
    try:
        dtype = np.dtype(dtype_fields)
    except (TypeError, ValueError) as exc:  # e.g. two fields of one name
        raise DataFormatError(f"{path}: PCD fields cannot be read together ({exc})") from None
    records = np.frombuffer(data, dtype=dtype, count=points, offset=pos)
    out = np.zeros((points, 4), np.float32)
    for col, name in enumerate(("x", "y", "z", intensity)):
        if name is not None:
            values = records[f"{name}__{fields.index(name)}"]
            out[:, col] = values[:, 0] if values.ndim > 1 else values  # COUNT > 1: the first
    return out


def _pcd_int(text: str) -> int:
    """A PCD header count: a non-negative integer of at most 12 digits (else ValueError)."""
    if not (text.isascii() and text.isdigit() and len(text) <= 12):
        raise ValueError(text)
    return int(text)


def _clip(text: str, limit: int = 80) -> str:
    text = text.encode("ascii", "backslashreplace").decode("ascii")
    text = "".join(c if c.isprintable() else " " for c in text)
    return text if len(text) <= limit else text[:limit] + "..."


# --------------------------------------------------------------------------- pose files
def _numeric_rows(
    path: Path, min_cols: int
) -> tuple[list[str] | None, list[tuple[int, list[str]]]]:
    """A CSV / whitespace table's optional header and its (line number, fields) rows."""
    text = read_text_checked(path, "pose file")
    header = None
    rows = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c for c in re.split(r"[,\s]+", line) if c]
        if not cells:  # only separators
            continue
        if not rows and header is None:
            try:
                float(cells[0])
            except ValueError:
                header = [c.strip().lower() for c in cells]
                continue
        if len(cells) < min_cols:
            raise DataFormatError(f"{path}: line {line_no}: expected at least {min_cols} values, "
                                  f"found {len(cells)}")
        rows.append((line_no, cells))
    return header, rows


def _floats(path: Path, line_no: int, cells: list[str]) -> np.ndarray:
    try:
        values = np.array([float(c) if len(c) <= 64 else "x" for c in cells], np.float64)
    except ValueError:
        raise DataFormatError(f"{path}: line {line_no}: cannot parse "
                              f"{_clip(' '.join(cells))}") from None
    if not np.isfinite(values).all():
        raise DataFormatError(f"{path}: line {line_no}: NaN or infinite value")
    return values


def _seconds(path: Path, line_no: int, value: float) -> float:
    if abs(value) > MAX_SECONDS:
        raise DataFormatError(f"{path}: line {line_no}: timestamp {value!r} s is out of range "
                              f"(|t| <= {MAX_SECONDS:g} s)")
    return value


def checked_pose(path: Path, line_no: int, pose: np.ndarray, what: str = "pose") -> np.ndarray:
    """A 4 x 4 pose that is a usable rigid transform: its rotation block invertible and of
    sane scale (|det| in [1e-3, 1e3]), its translation within 1e9 m; else one line naming it."""
    rot = pose[:3, :3]
    det = float(np.linalg.det(rot)) if np.abs(rot).max() <= 1e3 else np.inf
    if not 1e-3 <= abs(det) <= 1e3:
        raise DataFormatError(f"{path}: line {line_no}: the {what}'s rotation is singular or "
                              f"not a rotation (determinant {det:.3g}); expected a rigid "
                              "transform")
    if np.abs(pose[:3, 3]).max() > MAX_COORDINATE_M:
        raise DataFormatError(f"{path}: line {line_no}: the {what}'s translation is beyond "
                              f"{MAX_COORDINATE_M:g} m")
    return pose


RIGID_TOLERANCE = 1e-3


def read_transform(path: str | Path) -> np.ndarray:
    """A 4 x 4 rigid transform from a text file (16 numbers, or the top 12 of 3 x 4; lines
    starting with '#' are comments), checked like a pose."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: cannot read the transform: "
                              f"{getattr(exc, 'strerror', None) or exc}") from None
    cells = [c for line in text.splitlines() if not line.lstrip().startswith("#")
             for c in line.replace(",", " ").split()]
    if len(cells) not in (12, 16):
        raise DataFormatError(f"{path}: a transform is 12 or 16 numbers, found {len(cells)}")
    values = _floats(path, 1, cells)
    pose = pose_from_3x4(values[:12])
    if len(values) == 16 and not np.allclose(values[12:], [0, 0, 0, 1]):
        raise DataFormatError(f"{path}: the last row of a rigid transform is 0 0 0 1")
    pose = checked_pose(path, 1, pose, "transform")
    rot = pose[:3, :3]
    # a rotation's columns are orthonormal; 1e-3 leaves room for a matrix printed to 4 decimals
    if np.abs(rot.T @ rot - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(rot) < 0:
        scales = np.linalg.svd(rot, compute_uv=False)
        raise DataFormatError(f"{path}: not a rigid transform: its 3 x 3 block scales by "
                              f"{scales.max():.4g}..{scales.min():.4g}"
                              + (" and mirrors" if np.linalg.det(rot) < 0 else "")
                              + "; every pose would be rescaled (expected a rotation and a "
                                "translation, e.g. from ICP)")
    return pose


def pose_from_3x4(values: np.ndarray) -> np.ndarray:
    """A 4 x 4 pose from the 12 row-major values of its top 3 x 4 block."""
    pose = np.eye(4)
    pose[:3, :4] = np.asarray(values, np.float64).reshape(3, 4)
    return pose


def pose_from_quaternion(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """A 4 x 4 pose from a position and a unit quaternion (x, y, z, w), normalised here."""
    q = np.asarray(quat_xyzw, np.float64)
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        raise ValueError("zero quaternion")
    x, y, z, w = q / norm
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    pose[:3, 3] = xyz
    return pose


def quaternion_from_rotation(rot: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (for writing generic pose CSVs)."""
    m = np.asarray(rot, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2 * np.sqrt(tr + 1)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = s / 4
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    return np.array(q, np.float64)


def _scan_files(folder: Path, suffixes: tuple[str, ...] = SCAN_SUFFIXES) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes
             and not p.name.startswith(".")]
    kinds = {p.suffix.lower() for p in files}
    if len(kinds) > 1:
        raise DataFormatError(f"{folder}: mixed scan formats {sorted(kinds)}; keep one per folder")

    def key(p: Path) -> tuple:
        return (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.name)

    return sorted(files, key=key)


# --------------------------------------------------------------------------- KITTI
def _kitti_calib_tr(path: Path) -> np.ndarray | None:
    if not path.exists():
        return None
    for line_no, line in enumerate(read_text_checked(path, "calibration file").splitlines(),
                                   start=1):
        if line.startswith("Tr:") or line.startswith("Tr_velo_to_cam:"):
            values = line.split(":", 1)[1].split()
            if len(values) != 12:
                raise DataFormatError(f"{path}: line {line_no}: Tr has {len(values)} values, "
                                      "expected the 12 of a 3 x 4 matrix")
            return checked_pose(path, line_no, pose_from_3x4(_floats(path, line_no, values)),
                                "calibration Tr")
    return None


def read_kitti(sequence: str | Path, poses_path: str | Path | None = None) -> Recording:
    """A KITTI odometry sequence `sequences/NN` with `velodyne/NNNNNN.bin` and `times.txt`.

    Poses: `NN/poses.txt`, else the official `<root>/poses/NN.txt`, or `poses_path`: 12 values of
    the 3 x 4 matrix a line, row k for frame k (the file stem). They are camera-0 poses; when
    `calib.txt` holds `Tr` (velodyne to camera), the lidar's pose is `inv(Tr) @ P @ Tr`, a z-up
    frame whose origin is the first scan (x forward, y left): easting = x, northing = y.
    Without `Tr` the poses are taken as lidar poses already.
    """
    seq = Path(sequence)
    velodyne = seq / "velodyne"
    if not velodyne.is_dir():
        raise DataFormatError(f"{seq}: not a KITTI sequence (no velodyne/ folder)")
    files = _scan_files(velodyne, (".bin",))
    if not files:
        raise DataFormatError(f"{velodyne}: no .bin scans")
    bad = [p for p in files if not (p.stem.isascii() and p.stem.isdigit() and len(p.stem) <= 9)]
    if bad:
        raise DataFormatError(f"{bad[0]}: KITTI scan names are frame numbers (000000.bin)")
    frames = np.array([int(p.stem) for p in files])
    if poses_path is None:
        candidates = [seq / "poses.txt", seq.parent.parent / "poses" / f"{seq.name}.txt"]
        poses_path = next((c for c in candidates if c.is_file()), candidates[0])
    poses_path = Path(poses_path)
    _, rows = _numeric_rows(poses_path, 12)
    need = int(frames.max()) + 1
    if len(rows) < need:
        raise DataFormatError(f"{poses_path}: {len(rows)} poses, but {velodyne} has scans up to "
                              f"frame {need - 1} (fewer pose rows than scans)")
    raw = np.stack([checked_pose(poses_path, n, pose_from_3x4(_floats(poses_path, n, c[:12])))
                    for n, c in rows[:need]])
    tr = _kitti_calib_tr(seq / "calib.txt")
    if tr is not None:
        raw = np.linalg.inv(tr)[None] @ raw @ tr[None]
    times_path = seq / "times.txt"
    _, trows = _numeric_rows(times_path, 1)
    if len(trows) < need:
        raise DataFormatError(f"{times_path}: {len(trows)} timestamps, but {velodyne} has scans "
                              f"up to frame {need - 1}")
    times = np.array([_seconds(times_path, n, _floats(times_path, n, c[:1])[0])
                      for n, c in trows[:need]])
    return _checked(f"kitti_{seq.name}", seq, "kitti", times[frames], files, raw[frames],
                    Counter(), times_path)


# --------------------------------------------------------------------------- MulRan
def read_mulran(run: str | Path, tolerance_s: float = 0.05) -> Recording:
    """A MulRan run `<run>/Ouster/<ns>.bin` with `<run>/scan_poses.csv` (or `global_pose.csv`).

    Pose rows: timestamp (ns) and the 12 row-major values of the 3 x 4 pose (UTM-like: x =
    easting, y = northing), strictly increasing in time. Each scan gets the pose nearest in time;
    a scan with no pose within `tolerance_s` seconds is skipped and counted as
    `no_pose_within_tolerance` (MulRan's lidar runs before and after the GPS/INS).
    """
    run = Path(run)
    ouster = run / "Ouster"
    if not ouster.is_dir():
        raise DataFormatError(f"{run}: not a MulRan run (no Ouster/ folder)")
    files = _scan_files(ouster, (".bin",))
    if not files:
        raise DataFormatError(f"{ouster}: no .bin scans")
    bad = [p for p in files if not (p.stem.isascii() and p.stem.isdigit()
                                    and parse_int64(p.stem) is not None)]
    if bad:
        raise DataFormatError(f"{bad[0]}: MulRan scan names are nanosecond timestamps "
                              "(integers within int64)")
    poses_path = next((p for p in (run / "scan_poses.csv", run / "global_pose.csv")
                       if p.is_file()), run / "scan_poses.csv")
    _, rows = _numeric_rows(poses_path, 13)
    if not rows:
        raise DataFormatError(f"{poses_path}: no pose rows")
    pose_ns = []
    for n, c in rows:
        ns = parse_int64(c[0])
        if ns is None:
            raise DataFormatError(f"{poses_path}: line {n}: bad timestamp {_clip(c[0])!r} "
                                  "(nanoseconds, an integer within int64)")
        pose_ns.append(ns)
    pose_ns_a = np.array(pose_ns, np.int64)
    bad_order = np.flatnonzero(np.diff(pose_ns_a) <= 0)
    if len(bad_order):
        n = rows[int(bad_order[0]) + 1][0]
        raise DataFormatError(f"{poses_path}: line {n}: timestamps out of order")
    poses = np.stack([checked_pose(poses_path, n, pose_from_3x4(_floats(poses_path, n, c[1:13])))
                      for n, c in rows])
    scan_ns = np.array([int(p.stem) for p in files], np.int64)
    j = np.clip(np.searchsorted(pose_ns_a, scan_ns), 1, len(pose_ns_a) - 1) if len(
        pose_ns_a) > 1 else np.zeros(len(scan_ns), np.int64)
    if len(pose_ns_a) > 1:
        left_closer = np.abs(scan_ns - pose_ns_a[j - 1]) <= np.abs(pose_ns_a[j] - scan_ns)
        j = np.where(left_closer, j - 1, j)
    dt = np.abs(scan_ns - pose_ns_a[j]) / 1e9
    ok = dt <= tolerance_s
    skipped: Counter = Counter()
    if (~ok).any():
        skipped["no_pose_within_tolerance"] = int((~ok).sum())
    keep = np.flatnonzero(ok)
    return _checked(f"mulran_{run.name}", run, "mulran", scan_ns[keep] / 1e9,
                    [files[i] for i in keep], poses[j[keep]], skipped, ouster)


# --------------------------------------------------------------------------- generic
_QUAT_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def read_generic(folder: str | Path, poses_path: str | Path | None = None) -> Recording:
    """A folder of scans (`.bin` float32 N x 4, `.npy`, or `.pcd`) plus a pose CSV.

    Scans: the files directly in `folder`, or in `folder/scans/`, one format per folder, sorted by
    name (numerically when every name is a number). Poses: `poses_path`, else `folder/poses.csv`.
    Comma- or whitespace-separated; rows are `timestamp` (seconds) then either 7 values
    `x y z qx qy qz qw` or the 12 row-major values of the 3 x 4 pose. An optional header names
    the columns: `timestamp_ns` instead of `timestamp` means nanoseconds; a `file` column matches
    each row to the scan of that name, otherwise row k belongs to the k-th scan and the counts must
    agree. Timestamps must increase strictly.
    """
    folder = Path(folder)
    scans_dir = folder / "scans" if (folder / "scans").is_dir() else folder
    if not scans_dir.is_dir():
        raise DataFormatError(f"{folder}: not a folder of scans")
    files = _scan_files(scans_dir)
    if not files:
        raise DataFormatError(f"{scans_dir}: no .bin, .npy or .pcd scans")
    poses_path = Path(poses_path) if poses_path is not None else folder / "poses.csv"
    header, rows = _numeric_rows(poses_path, 8)
    if not rows:
        raise DataFormatError(f"{poses_path}: no pose rows")
    scale = 1.0
    file_col = None
    if header is not None:
        if "file" in header or "path" in header:
            file_col = header.index("file" if "file" in header else "path")
        if "timestamp_ns" in header:
            scale = 1e-9
    width = len(rows[0][1])
    ragged = next(((n, len(c)) for n, c in rows if len(c) != width), None)
    if ragged is not None:
        raise DataFormatError(f"{poses_path}: line {ragged[0]}: {ragged[1]} values, the first "
                              f"row has {width} (every row needs the same columns)")
    if header is not None and len(header) != width:
        raise DataFormatError(f"{poses_path}: the header names {len(header)} columns, the rows "
                              f"have {width}")
    cols = list(range(width))
    if file_col is not None:
        cols.remove(file_col)
    if header is not None and all(c in header for c in _QUAT_COLUMNS):
        tcol = next((header.index(c) for c in ("timestamp", "timestamp_ns", "time", "t")
                     if c in header), None)
        if tcol is None:
            raise DataFormatError(f"{poses_path}: header {header} has no timestamp column")
        layout, value_cols = "quat", [header.index(c) for c in _QUAT_COLUMNS]
    else:
        tcol, value_cols = cols[0], cols[1:]
        if len(value_cols) not in (7, 12):
            raise DataFormatError(f"{poses_path}: rows must be timestamp + 7 values (x y z qx qy "
                                  f"qz qw) or + 12 (3 x 4 pose), found {len(cols)} columns")
        layout = "quat" if len(value_cols) == 7 else "matrix"
    times, poses, names = [], [], []
    for n, cells in rows:
        v = _floats(poses_path, n, [cells[tcol]] + [cells[c] for c in value_cols])
        times.append(_seconds(poses_path, n, v[0] * scale))
        if layout == "quat":
            if np.abs(v[4:8]).max() > 1e6:
                raise DataFormatError(f"{poses_path}: line {n}: quaternion out of range")
            try:
                pose = pose_from_quaternion(v[1:4], v[4:8])
            except ValueError:
                raise DataFormatError(f"{poses_path}: line {n}: zero quaternion") from None
        else:
            pose = pose_from_3x4(v[1:13])
        poses.append(checked_pose(poses_path, n, pose))
        if file_col is not None:
            names.append(cells[file_col])
    if file_col is not None:
        by_name = {p.name: p for p in files} | {p.stem: p for p in files}
        missing = [nm for nm in names if nm not in by_name]
        if missing:
            raise DataFormatError(f"{poses_path}: scan {missing[0]!r} not found in {scans_dir}")
        paths = [by_name[nm] for nm in names]
    else:
        if len(rows) < len(files):
            raise DataFormatError(f"{poses_path}: {len(rows)} pose rows for {len(files)} scans "
                                  f"in {scans_dir} (fewer pose rows than scans)")
        if len(rows) > len(files):
            raise DataFormatError(f"{poses_path}: {len(rows)} pose rows for {len(files)} scans "
                                  f"in {scans_dir}; add a `file` column to say which is which")
        paths = files
    return _checked(f"generic_{folder.name}", folder, "generic", np.array(times), paths,
                    np.stack(poses), Counter(), poses_path)


# --------------------------------------------------------------------------- dispatch
def is_recording(fmt: str, path: str | Path) -> bool:
    """Whether `path` itself is one recording of format `fmt` (rather than a folder of them)."""
    path = Path(path)
    if fmt == "kitti":
        return (path / "velodyne").is_dir()
    if fmt == "mulran":
        return (path / "Ouster").is_dir()
    if fmt == "generic":
        return (path / "poses.csv").is_file()
    raise DataFormatError(f"unknown raw format {fmt!r} (expected one of {', '.join(FORMATS)})")


def discover_recordings(fmt: str, paths: list[str | Path]) -> list[Path]:
    """The recordings named by `paths`: each is a recording or a folder of them (sorted by name;
    KITTI: a `sequences/` folder or the dataset root holding one)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise DataFormatError(f"{p}: input not found")
        if is_recording(fmt, p):
            out.append(p)
            continue
        base = p / "sequences" if fmt == "kitti" and (p / "sequences").is_dir() else p
        if not base.is_dir():
            raise DataFormatError(f"{p}: neither a {fmt} recording nor a folder of them")
        try:
            found = sorted(c for c in base.iterdir() if c.is_dir() and is_recording(fmt, c))
        except OSError as exc:
            raise DataFormatError(f"{p}: cannot list: {exc.strerror or exc}") from None
        if not found:
            raise DataFormatError(f"{p}: neither a {fmt} recording nor a folder of them")
        out.extend(found)
    return out


def read_recording(fmt: str, path: str | Path, poses_path: str | Path | None = None,
                   tolerance_s: float = 0.05) -> Recording:
    """One recording of format `fmt` ('kitti', 'mulran' or 'generic')."""
    if fmt == "kitti":
        return read_kitti(path, poses_path)
    if fmt == "mulran":
        return read_mulran(path, tolerance_s)
    if fmt == "generic":
        return read_generic(path, poses_path)
    raise DataFormatError(f"unknown raw format {fmt!r} (expected one of {', '.join(FORMATS)})")
