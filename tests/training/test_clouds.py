"""Cloud loading on the PointNetVLAD scale, and the training-set Dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ualpr.data.clouds import CloudDataset, collate_clouds, load_cloud
from ualpr.data.formats import write_mulran_npy, write_pointnetvlad_bin
from ualpr.data.preprocess import normalise_pointnetvlad
from ualpr.data.sets import load_training_set
from ualpr.errors import DataFormatError


def test_bin_is_returned_as_stored(tmp_path) -> None:
    pts = np.random.default_rng(0).uniform(-1, 1, (4096, 3))
    write_pointnetvlad_bin(tmp_path / "a.bin", pts)
    cloud = load_cloud(tmp_path, "a.bin")
    assert cloud.dtype == np.float32 and cloud.shape == (4096, 3)
    np.testing.assert_array_equal(cloud, pts.astype(np.float32))


def test_npy_is_centred_and_scaled_by_largest_coordinate(tmp_path) -> None:
    pts = np.array([[10.0, 0.0, 1.0, 0.5], [30.0, 4.0, 1.0, 0.1], [20.0, 2.0, 4.0, 0.9]])
    write_mulran_npy(tmp_path / "m.npy", pts)
    cloud = load_cloud(tmp_path, "m.npy")
    centred = pts[:, :3] - pts[:, :3].mean(0)
    np.testing.assert_allclose(cloud, centred / np.abs(centred).max(), rtol=1e-6)
    assert cloud.shape == (3, 3) and np.abs(cloud).max() == pytest.approx(1.0)
    assert np.allclose(normalise_pointnetvlad(np.zeros((4, 3))), 0)  # degenerate: stays finite


def test_unknown_suffix_is_a_format_error(tmp_path) -> None:
    with pytest.raises(DataFormatError, match="unknown submap format"):
        load_cloud(tmp_path, "x.pcd")


def test_dataset_returns_cloud_and_index_and_caches(tiny_world) -> None:
    ts = load_training_set(tiny_world.root / "training_queries_tiny.pickle")
    ds = CloudDataset(ts, cache=True)
    cloud, index = ds[5]
    assert index == 5 and cloud.shape == (128, 3) and cloud.dtype == torch.float32
    torch.testing.assert_close(cloud, torch.from_numpy(load_cloud(ts.root,
                                                                  ts.tuples[5].rel_scan_filepath)))
    cloud.zero_()  # callers may modify what they get without corrupting the cache
    assert ds[5][0].abs().sum() > 0
    clouds, labels = collate_clouds([ds[1], ds[2]])
    assert clouds.shape == (2, 128, 3) and labels.tolist() == [1, 2]
    with pytest.raises(DataFormatError, match="point counts"):
        collate_clouds([ds[1], (torch.zeros(5, 3), 0)])
