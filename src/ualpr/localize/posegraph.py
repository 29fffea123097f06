"""Accepted closures as pose-graph edges a SLAM back end reads as they are (g2o's format).

Each accepted closure of scan i to map entry j (vertex ids: scan indices) is one line

    EDGE_SE3:QUAT i j x y z qx qy qz qw  I11 I12 ... I16 I22 ... I66

with the measurement T_query_from_match (pose_j = pose_i @ T; translation, then the unit
quaternion with qw >= 0) and the upper triangle of its 6 x 6 information matrix over g2o's
error (translation, then the quaternion's vector part). The information is the registration's
Gauss-Newton Hessian (over a perturbation of the match's pose in its own frame, rotation
first), reordered and scaled for the quaternion part (q ~ theta / 2, so the rotation rows and
columns double). It counts every point correspondence as independent, so it is confident; a
back end that robustifies closures (a switchable or Cauchy kernel) is the usual companion.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ualpr.errors import DataFormatError
from ualpr.fileio import write_text_atomic

TAG = "EDGE_SE3:QUAT"


def g2o_information(hessian: np.ndarray) -> np.ndarray:
    """A registration Hessian (rotation, translation) as the information over g2o's error
    (translation, quaternion vector part)."""
    h = np.asarray(hessian, np.float64).reshape(6, 6)
    order = [3, 4, 5, 0, 1, 2]
    h = h[np.ix_(order, order)]
    scale = np.diag([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    return scale @ h @ scale


def edge_line(i: int, j: int, transform: np.ndarray, information: np.ndarray) -> str:
    """One g2o edge from vertex i to vertex j with measurement `transform` (4, 4)."""
    t = np.asarray(transform, np.float64)
    q = Rotation.from_matrix(t[:3, :3]).as_quat()  # x, y, z, w
    if q[3] < 0:
        q = -q
    upper = information[np.triu_indices(6)]
    numbers = [*t[:3, 3], *q, *upper]
    return f"{TAG} {i} {j} " + " ".join(f"{v:.9g}" for v in numbers)


def write_pose_graph(path: str | Path, result: Any) -> int:
    """The accepted closures of a verified `SessionResult` as g2o edges (vertex ids: the
    recording's scan indices); returns how many."""
    lines = []
    scan_of = result.map_scans
    for i, (hit, check) in enumerate(zip(result.hits, result.verified or [], strict=True)):
        if not hit.accepted or check is None or check.verification is None:
            continue
        v = check.verification
        j = int(scan_of[hit.index]) if scan_of is not None else hit.index
        lines.append(edge_line(i, j, v.transform, g2o_information(v.information)))
    write_text_atomic(Path(path), "".join(line + "\n" for line in lines))
    return len(lines)


def read_pose_graph(path: str | Path) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """The EDGE_SE3:QUAT edges of a g2o file: (i, j, transform (4, 4), information (6, 6))."""
    path = Path(path)
    edges = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0] != TAG:
            continue
        try:
            i, j = int(parts[1]), int(parts[2])
            values = np.array([float(x) for x in parts[3:]])
        except (IndexError, ValueError):
            raise DataFormatError(f"{path}:{number}: not a {TAG} line") from None
        if len(values) != 7 + 21:
            raise DataFormatError(f"{path}:{number}: a {TAG} line has 30 fields, found "
                                  f"{len(parts)}")
        transform = np.eye(4)
        transform[:3, 3] = values[:3]
        transform[:3, :3] = Rotation.from_quat(values[3:7]).as_matrix()
        information = np.zeros((6, 6))
        information[np.triu_indices(6)] = values[7:]
        information = information + np.triu(information, 1).T
        edges.append((i, j, transform, information))
    return edges
