"""Sensor presets, per-environment sensors and the narrow horizontal field of view."""

from __future__ import annotations

import numpy as np
import pytest

from ualpr.data.synthetic.config import SENSOR_PRESETS, SensorSpec, parse_config
from ualpr.data.synthetic.generate import lidar_config
from ualpr.data.synthetic.lidar import Lidar, LidarConfig, Pose, Scene
from ualpr.errors import ConfigError


def _ring_of_boxes() -> Scene:
    """Boxes all around the sensor, so a spinning lidar sees returns at every azimuth."""
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    boxes = [[12 * np.cos(a), 12 * np.sin(a), a, 1.0, 2.0, 0.0, 6.0, 0.5] for a in angles]
    return Scene(boxes=np.array(boxes))


def test_a_preset_fills_the_fields_and_given_fields_win() -> None:
    s = SensorSpec.model_validate("vlp16")
    assert (s.preset, s.beams, s.vfov_deg) == ("vlp16", 16, (-15.0, 15.0))
    s = SensorSpec.model_validate({"preset": "avia", "range_noise_m": 0.05})
    assert s.hfov_deg == SENSOR_PRESETS["avia"]["hfov_deg"] and s.range_noise_m == 0.05
    assert SensorSpec.model_validate(s.model_dump(mode="json")) == s  # round trip
    assert SensorSpec.model_validate("os1-64") == SensorSpec(preset="os1-64")
    assert SensorSpec(preset="os1-64").beams == SensorSpec().beams


def test_an_unknown_preset_names_the_choices() -> None:
    with pytest.raises(ConfigError, match=r"environments\.0\.sensor.*unknown sensor preset "
                                          r"'vlp17'.*vlp16"):
        parse_config({"environments": [{"name": "a", "style": "suburb", "sensor": "vlp17"}]})


def test_environments_have_their_own_sensor_or_the_configs() -> None:
    cfg = parse_config({"sensor": "hdl32", "environments": [
        {"name": "a", "style": "suburb"}, {"name": "b", "style": "suburb", "sensor": "avia"}]})
    assert lidar_config(cfg, "a").beams == 32
    b = lidar_config(cfg, "b")
    assert (b.beams, b.hfov_deg) == (80, 70.4)


def test_a_narrow_view_sees_only_its_azimuths_and_what_a_spinning_one_sees_there() -> None:
    scene = _ring_of_boxes()
    quiet = dict(beams=16, columns=720, range_noise_m=0.0, dropout=0.0, dropout_far=0.0)
    wide, _ = Lidar(LidarConfig(**quiet)).scan(scene, Pose(0, 0, 0.3), np.random.default_rng(0))
    narrow, _ = Lidar(LidarConfig(**quiet, hfov_deg=70.0)).scan(scene, Pose(0, 0, 0.3),
                                                                  np.random.default_rng(0))
    az_wide = np.degrees(np.arctan2(wide[:, 1], wide[:, 0]))
    az = np.degrees(np.arctan2(narrow[:, 1], narrow[:, 0]))
    assert len(narrow) > 100 and np.abs(az).max() <= 35.0 + 0.5
    assert np.abs(az_wide).max() > 170  # the spinning one sees all around
    # without noise, the narrow scan is exactly the spinning scan's points within the view
    expect = wide[np.abs(az_wide) <= 35.0]
    key = lambda p: p[np.lexsort(p.T[::-1])]  # noqa: E731
    np.testing.assert_allclose(key(narrow), key(expect), atol=1e-9)


def test_a_full_turn_drops_no_ray() -> None:
    lidar = Lidar(LidarConfig(beams=8, columns=64))
    assert lidar.in_view.all() and len(lidar.in_view) == 8 * 64
