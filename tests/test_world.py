"""World: H-Alt-like model error within the DESIGN.md ranges, pose transform, GNSS error model."""

from __future__ import annotations

import numpy as np
import pytest

from inspector.camera import look_at
from inspector.plant import LayoutSpec, generate_layout
from sitl.world import GnssErrorModel, Lighting, World


@pytest.fixture(scope="module")
def plant():
    return generate_layout(LayoutSpec(benches_cols=((10, 10), (10, 10))), "w", (14.0, 50.0, 300.0))


def test_model_offset_ranges_and_rigid_part(plant):
    for seed in range(8):
        w = World.random(plant, seed)
        o = w.offset
        assert 1.0 <= np.hypot(*o.horizontal_m) <= 3.0
        assert 0.5 <= abs(o.height_m) <= 2.0 and abs(o.yaw_deg) <= 1.0
        # rigid part: model = R truth + t, plus per-bench jitter of ~0.1 m
        resid = w.model.corners_m - o.apply(w.truth.corners_m)
        for b in w.truth.benches():
            r = resid[b.module_indices].reshape(-1, 3)
            assert np.allclose(r, r[0], atol=1e-9)  # one translation per bench
            assert np.linalg.norm(r[0]) < 0.6
        assert 0.02 < np.abs(resid).mean() < 0.3
    a, b = World.random(plant, 3), World.random(plant, 3)
    assert np.array_equal(a.model.corners_m, b.model.corners_m)
    assert not np.array_equal(a.model.corners_m, World.random(plant, 4).model.corners_m)


def test_pose_in_model_keeps_relative_geometry(plant):
    w = World.random(plant, 1)
    pose = look_at((5.0, -15.0, 9.0), (5.0, 0.0, 1.0))
    pm = w.pose_in_model(pose)
    p_true = w.truth.corners_m[7, 0]
    p_model = w.offset.apply(p_true)
    cam_true = pose.r_world_from_cam.T @ (p_true - pose.position_m)
    cam_model = pm.r_world_from_cam.T @ (p_model - pm.position_m)
    np.testing.assert_allclose(cam_true, cam_model, atol=1e-9)


def test_gnss_error_model_statistics_and_determinism():
    t = np.arange(0.0, 600.0, 0.1)
    p = np.zeros((t.size, 3))
    v = np.zeros((t.size, 3))
    g = GnssErrorModel(5, bias_sigma_m=(1.0, 1.0, 1.5), walk_m_sqrt_s=0.0, white_sigma_m=(0.2, 0.2, 0.4))
    fx = g.measure(t, p, v)
    err = fx.enu_m - g.bias_m
    assert np.allclose(err.std(axis=0), (0.2, 0.2, 0.4), rtol=0.05)
    assert np.allclose(fx.enu_m.mean(axis=0), g.bias_m, atol=0.02)
    again = GnssErrorModel(5, bias_sigma_m=(1.0, 1.0, 1.5), walk_m_sqrt_s=0.0, white_sigma_m=(0.2, 0.2, 0.4))
    assert np.array_equal(again.measure(t, p, v).enu_m, fx.enu_m)
    # a shorter log is a prefix of the longer one
    assert np.array_equal(again.measure(t[:100], p[:100], v[:100]).enu_m, fx.enu_m[:100])
    # random walk grows like sqrt(t)
    rw = GnssErrorModel(6, bias_sigma_m=(0, 0, 0), walk_m_sqrt_s=0.05, white_sigma_m=(0, 0, 0))
    drift = np.array([rw.measure(t, p, v).enu_m[-1, 0] for rw in (GnssErrorModel(s, (0, 0, 0), 0.05, (0, 0, 0)) for s in range(40))])
    assert 0.5 * 0.05 * np.sqrt(600) < drift.std() < 1.5 * 0.05 * np.sqrt(600)


def test_gnss_dropouts():
    t = np.arange(0.0, 300.0, 0.1)
    g = GnssErrorModel(1, dropout_rate_hz=0.05, dropout_duration_s=3.0)
    fx = g.measure(t, np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    assert 0 < (~fx.valid).sum() < t.size
    assert np.isnan(fx.enu_m[~fx.valid]).all() and np.isfinite(fx.enu_m[fx.valid]).all()


def test_lighting_validation_and_sun_angles():
    light = Lighting.from_sun_angles(180.0, 30.0)
    np.testing.assert_allclose(light.sun, (0.0, -np.cos(np.radians(30)), np.sin(np.radians(30))), atol=1e-12)
    with pytest.raises(ValueError):
        Lighting(sun_dir_enu=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        GnssErrorModel(0, walk_m_sqrt_s=-1.0)
