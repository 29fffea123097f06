"""Geometric verification: a known relative pose is recovered, a wrong top-1 is re-ranked
below the right one, the registration library's conventions are what the code assumes, and
a real pair of the development recordings registers (skipped without them)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import DriveConfig, drive_poses, simulate_drive
from ualpr.errors import ConfigError
from ualpr.localize.verified import relative_pose_error
from ualpr.verification import (
    Verifier,
    VerifyOptions,
    load_verify_options,
    rank,
    tilt_of,
)
from ualpr.verification.bev import yaw_rotation

HKU = Path(__file__).resolve().parents[2] / ".." / "shared" / "real" / "hku_pair"
LOOP = DriveConfig(radius_m=40.0, laps=2.0, step_m=5.0)


@pytest.fixture(scope="module")
def drive():
    """Two laps of the generated loop (a scan every 5 m): times, poses and scans."""
    lidar = LidarConfig(beams=32, columns=720, mount_height_m=LOOP.mount_height_m)
    scans = [(pose, pts[:, :3].astype(np.float64))
             for _, pose, pts in simulate_drive(LOOP, lidar, seed=0)]
    return scans


def _transform(yaw_deg: float, xyz: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = yaw_rotation(math.radians(yaw_deg))
    t[:3, 3] = xyz
    return t


def test_a_known_transform_is_recovered(drive) -> None:
    """A scan and the same scan moved by a known pose (3 m, 20 degrees): verification gives
    that pose within 0.1 m and 0.5 degrees, and full overlap."""
    _, points = drive[3]
    truth = _transform(20.0, (2.0, -2.2, 0.0))  # T_query_from_candidate
    query = (truth[:3, :3] @ points.T).T + truth[:3, 3]
    verifier = Verifier()
    result = verifier.verify(verifier.geometry(query), [verifier.geometry(points)])[0]
    t_err, r_err = relative_pose_error(result.transform, truth)
    assert t_err < 0.1 and r_err < 0.5
    assert result.score > 0.5  # the same scan, thinned to 1,500 voxels two ways
    assert result.evidence["translation_m"] == pytest.approx(np.linalg.norm(truth[:3, 3]),
                                                             abs=0.1)


def test_a_revisit_registers_to_its_pose_and_a_wrong_top1_is_reranked(drive) -> None:
    """The second lap's scan of a place against the first lap's (the poses say where they
    were): its relative pose is recovered; put behind a wrong candidate from the far side of
    the loop, the right one becomes the verified top-1 and the wrong one scores far lower."""
    times, poses = drive_poses(LOOP)
    n = len(poses) // 2
    query_i, right_i = n + 4, 4  # the same place, one lap apart
    far_i = 4 + n // 2  # half a loop away: another place
    verifier = Verifier()
    geo = {i: verifier.geometry(drive[i][1]) for i in (query_i, right_i, far_i)}
    results = verifier.verify(geo[query_i], [geo[far_i], geo[right_i]])
    assert rank(results) == 1
    assert results[1].score > 0.5 and results[1].score > results[0].score + 0.25
    truth = np.linalg.inv(poses[query_i]) @ poses[right_i]
    t_err, r_err = relative_pose_error(results[1].transform, truth)
    assert t_err < 0.3 and r_err < 1.0


def test_levelling_reads_roll_and_pitch_and_never_the_heading(drive) -> None:
    """Gravity levels a tilted scan (a handheld sensor): the same relative pose comes out,
    whatever heading the pose passed for gravity says."""
    _, points = drive[3]
    tilt = Rotation.from_euler("xy", [12.0, -8.0], degrees=True).as_matrix()
    tilted = points @ tilt  # the sensor tilted: body = tilt^T world
    truth = _transform(-15.0, (1.5, 1.0, 0.0))
    query = (truth[:3, :3] @ points.T).T + truth[:3, 3]
    verifier = Verifier()
    for heading in (0.0, 2.0):  # the heading of the "pose" does not matter
        pose = yaw_rotation(heading) @ tilt
        np.testing.assert_allclose(tilt_of(pose), tilt, atol=1e-12)
        cand = verifier.geometry(tilted, gravity=pose)
        result = verifier.verify(verifier.geometry(query), [cand])[0]
        # pose_query = pose_cand @ T: the candidate's body frame is the tilted one
        body_truth = truth.copy()
        body_truth[:3, :3] = truth[:3, :3] @ tilt
        t_err, r_err = relative_pose_error(result.transform, body_truth)
        assert t_err < 0.1 and r_err < 0.5


def test_small_gicp_conventions() -> None:
    """The Hessian's order (rotation, then translation) and frame (the source's): a corridor
    along the target's x leaves translation along x unconstrained, which in a source turned by
    90 degrees is its y."""
    from ualpr.verification.registration import align, prepare_cloud

    rng = np.random.default_rng(0)
    n = 4000
    corridor = np.concatenate([
        np.c_[rng.uniform(-20, 20, n), np.full(n, 3.0), rng.uniform(0, 3, n)],
        np.c_[rng.uniform(-20, 20, n), np.full(n, -3.0), rng.uniform(0, 3, n)],
        np.c_[rng.uniform(-20, 20, n), rng.uniform(-3, 3, n), np.zeros(n)]])
    turn = yaw_rotation(math.pi / 2)
    target = prepare_cloud(corridor, 0.3, 10)
    source = prepare_cloud(corridor @ turn, 0.3, 10)  # p_source = turn^T p_target
    init = np.eye(4)
    init[:3, :3] = turn
    result = align(target.voxel_map(), source, init, 1.0, 20)
    weakest = np.linalg.eigh(result.hessian)[1][:, 0]
    assert abs(weakest[4]) > 0.99  # the source's y translation


def test_the_shipped_configuration_is_the_default_and_configs_are_checked(tmp_path) -> None:
    assert load_verify_options("default") == VerifyOptions()
    bad = tmp_path / "bad.yaml"
    bad.write_text("fine_voxel_m: 2.0\ncoarse_voxel_m: 1.0\n")
    with pytest.raises(ConfigError, match="fine_voxel_m"):
        load_verify_options(bad)
    bad.write_text("overlap: 0.5\n")
    with pytest.raises(ConfigError, match="unknown key 'overlap'"):
        load_verify_options(bad)


def test_an_empty_scan_verifies_to_nothing(drive) -> None:
    verifier = Verifier()
    good = verifier.geometry(drive[0][1])
    empty = verifier.geometry(np.zeros((0, 3)))
    assert verifier.verify(good, [empty])[0].score == 0.0
    assert verifier.verify(empty, [good])[0].score == 0.0


@pytest.mark.skipif(not HKU.is_dir(), reason=f"development recordings not found at {HKU}")
def test_a_real_revisit_of_the_development_pair_registers() -> None:
    """HKU_1 scans 120 and 8, ~2 m apart a lap apart (Livox Avia, handheld): the relative pose
    of the SLAM poses, within 0.5 m and 2 degrees."""
    from ualpr.data.raw import read_recording

    rec = read_recording("kitti", HKU / "HKU_1")
    xy = rec.positions()
    query = 200
    far = np.flatnonzero(rec.timestamps < rec.timestamps[query] - 30)
    match = int(far[np.argmin(np.hypot(*(xy[far] - xy[query]).T))])
    verifier = Verifier()
    geo = [verifier.geometry(rec.load(rec.paths[i])[:, :3], gravity=rec.poses[i][:3, :3])
           for i in (query, match)]
    result = verifier.verify(geo[0], [geo[1]])[0]
    truth = np.linalg.inv(rec.poses[query]) @ rec.poses[match]
    t_err, r_err = relative_pose_error(result.transform, truth)
    assert t_err < 0.5 and r_err < 2.0 and result.score > 0.4
