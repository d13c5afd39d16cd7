"""Cameras: intrinsics, pose conventions, and rays checked against Mitsuba's own sensor."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.camera import (CameraArrays, Intrinsics, gl_to_mitsuba, gl_to_opencv, image_rays,
                           look_at, mitsuba_principal_point_offsets, mitsuba_sensor_dict,
                           mitsuba_to_gl, opencv_to_gl, orbit_poses, rays_for_pixels, rays_numpy,
                           spherical_pose)


def _roll(c2w, deg):
    """Rotate a camera about its own viewing axis by ``deg`` degrees."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return c2w @ rz


def _mitsuba_rays(sensor_dict, K):
    """Mitsuba's rays at every pixel centre, film position ((i + 0.5) / W, (j + 0.5) / H)."""
    sensor = mi.load_dict(sensor_dict)
    i, j = np.meshgrid(np.arange(K.width), np.arange(K.height))
    i, j = i.ravel(), j.ravel()
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((i + 0.5) / K.width, (j + 0.5) / K.height),
                               mi.Point2f(0.5, 0.5))
    return np.array(ray.o, dtype=np.float64).T, np.array(ray.d, dtype=np.float64).T, i, j


def _ray_error(c2w_mitsuba_gl, c2w_ref, K, dict_fn=mitsuba_sensor_dict):
    """Max distance between Mitsuba rays (sensor built from c2w_mitsuba_gl) and drnerf rays
    for c2w_ref: direction difference and distance of the camera centre from Mitsuba's line."""
    om, dm, i, j = _mitsuba_rays(dict_fn(c2w_mitsuba_gl, K), K)
    o, d = rays_numpy(c2w_ref, K, i + 0.5, j + 0.5)
    # Mitsuba starts rays at the near-clip plane: compare lines, not origins
    foot = om - dm * np.sum((om - o) * dm, axis=-1, keepdims=True)
    return max(np.abs(dm - d).max(), np.abs(foot - o).max())


CAMERAS = [
    ("front", look_at([0.0, -4.0, 0.0], [0.0, 0.0, 0.0]), Intrinsics.from_camera_angle_x(0.69, 16, 16)),
    ("oblique", look_at([2.0, -3.0, 2.5], [0.2, 0.1, -0.3]), Intrinsics.from_camera_angle_x(1.1, 24, 24)),
    ("rolled", _roll(look_at([-3.0, 1.0, 1.5], [0.0, 0.0, 0.0]), 35.0),
     Intrinsics.from_camera_angle_x(0.8, 20, 20)),
    ("non-square", spherical_pose(120.0, 30.0, 4.0), Intrinsics.from_camera_angle_x(0.9, 32, 18)),
    ("offset principal point", _roll(spherical_pose(-60.0, 10.0, 3.0, target=(0.5, 0.0, 0.2)), -20.0),
     Intrinsics(40.0, 40.0, 13.3, 5.2, 30, 14)),
]


# ---------------------------------------------------------------------------------------------
# Intrinsics
# ---------------------------------------------------------------------------------------------

def test_intrinsics_from_camera_angle_x_hand_values():
    K = Intrinsics.from_camera_angle_x(math.radians(90.0), 200, 100)
    # f = 0.5 * 200 / tan(45 deg) = 100
    assert K.fx == pytest.approx(100.0) and K.fy == pytest.approx(100.0)
    assert (K.cx, K.cy, K.width, K.height) == (100.0, 50.0, 200, 100)
    assert K.camera_angle_x == pytest.approx(math.radians(90.0))
    assert K.camera_angle_y == pytest.approx(2 * math.atan(0.5))
    np.testing.assert_allclose(K.matrix(), [[100, 0, 100], [0, 100, 50], [0, 0, 1]])
    # the lego scene's value: f = 0.5 * 800 / tan(0.5 * 0.6911112) = 1111.111
    assert Intrinsics.from_camera_angle_x(0.6911112070083618, 800, 800).fx == pytest.approx(
        1111.111, abs=1e-3)


def test_intrinsics_from_nerfstudio_and_transforms():
    K = Intrinsics.from_focal(500.0, 510.0, 320.5, 240.25, 640, 480)
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (500.0, 510.0, 320.5, 240.25, 640, 480)
    meta = {"fl_x": 500.0, "fl_y": 510.0, "cx": 320.5, "cy": 240.25, "w": 640, "h": 480}
    assert Intrinsics.from_transforms(meta) == K
    blender = Intrinsics.from_transforms({"camera_angle_x": math.radians(90.0)}, 200, 100)
    assert blender.fx == pytest.approx(100.0) and blender.cy == 50.0
    with pytest.raises(ValueError):
        Intrinsics.from_transforms({"camera_angle_x": 0.7})  # no size anywhere
    with pytest.raises(ValueError):
        Intrinsics.from_transforms({"w": 10, "h": 10})  # no focal length


def test_intrinsics_scaled_keeps_pixel_geometry():
    K = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    K2 = K.scaled(2)
    assert (K2.fx, K2.cx, K2.cy, K2.width, K2.height) == (250.0, 160.0, 120.0, 320, 240)
    assert K2.camera_angle_x == pytest.approx(K.camera_angle_x)
    # the ray through downscaled pixel (0, 0)'s centre = the ray through the centre of the
    # 2x2 block of full-size pixels it averages, i.e. full-size position (1, 1)
    c2w = spherical_pose(30.0, 20.0, 4.0)
    _, d_small = rays_numpy(c2w, K2, 0.5, 0.5)
    _, d_full = rays_numpy(c2w, K, 1.0, 1.0)
    np.testing.assert_allclose(d_small, d_full, atol=1e-12)


@pytest.mark.parametrize("kwargs", [dict(fx=0.0), dict(fy=-1.0), dict(width=0), dict(height=2.5),
                                    dict(cx=float("nan"))])
def test_intrinsics_reject_bad_values(kwargs):
    args = dict(fx=10.0, fy=10.0, cx=5.0, cy=5.0, width=10, height=10)
    args.update(kwargs)
    with pytest.raises(ValueError):
        Intrinsics(**args)


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------

def test_look_at_hand_worked_axes():
    c2w = look_at([0.0, -4.0, 0.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    # looking along +Y with +Z up: right = +X, up = +Z, back (camera +Z) = -Y
    np.testing.assert_allclose(c2w, [[1, 0, 0, 0], [0, 0, -1, -4], [0, 1, 0, 0], [0, 0, 0, 1]],
                               atol=1e-15)


def test_look_at_centre_pixel_points_at_target(rng):
    K = Intrinsics.from_camera_angle_x(0.7, 33, 21)  # odd sizes: pixel (16, 10) is the centre
    for _ in range(5):
        eye, target = rng.normal(size=3) * 3, rng.normal(size=3) * 0.5
        c2w = look_at(eye, target)
        np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
        o, d = rays_numpy(c2w, K, 16 + 0.5, 10 + 0.5)
        np.testing.assert_allclose(o + d * np.linalg.norm(target - eye), target, atol=1e-12)


def test_spherical_and_orbit_poses():
    c2w = spherical_pose(90.0, 30.0, 4.0, target=(1.0, 0.0, 0.0))
    # eye = target + 4 (cos30 cos90, cos30 sin90, sin30) = (1, 3.4641, 2)
    np.testing.assert_allclose(c2w[:3, 3], [1.0, 4 * math.cos(math.radians(30)), 2.0], atol=1e-12)
    np.testing.assert_allclose(-c2w[:3, 2], -np.array([0, math.cos(math.radians(30)), 0.5]),
                               atol=1e-12)
    poles = spherical_pose([0.0, 0.0], [90.0, -90.0], 2.0)  # +Z up is degenerate there
    np.testing.assert_allclose(poles[:, :3, 3], [[0, 0, 2], [0, 0, -2]], atol=1e-12)
    orbit = orbit_poses(8, 30.0, 4.0)
    assert orbit.shape == (8, 4, 4)
    np.testing.assert_allclose(np.linalg.norm(orbit[:, :3, 3], axis=-1), 4.0)
    np.testing.assert_allclose(orbit[:, 2, 3], 2.0)  # z = 4 sin 30
    np.testing.assert_allclose(orbit[2, :3, 3], [0.0, 4 * math.cos(math.radians(30)), 2.0],
                               atol=1e-12)  # k = 2 of 8 sits at azimuth 90
    with pytest.raises(ValueError):
        look_at([0, 0, 3], [0, 0, 0], up=(0, 0, 1))


def test_conversions_round_trip_and_keep_det_plus_one(rng):
    poses = np.stack([_roll(spherical_pose(a, e, 3.0), r) for a, e, r in
                      rng.uniform([-180, -80, -180], [180, 80, 180], size=(6, 3))])
    for to, back in [(gl_to_mitsuba, mitsuba_to_gl), (gl_to_opencv, opencv_to_gl)]:
        converted = to(poses)
        np.testing.assert_allclose(back(converted), poses, atol=1e-15)
        np.testing.assert_allclose(np.linalg.det(converted[:, :3, :3]), 1.0, atol=1e-12)
        np.testing.assert_allclose(converted[:, :3, 3], poses[:, :3, 3])
    # Mitsuba looks down its +Z, which is the GL camera's -Z; OpenCV's +Y is image-down
    np.testing.assert_allclose(gl_to_mitsuba(poses)[:, :3, 2], -poses[:, :3, 2])
    np.testing.assert_allclose(gl_to_opencv(poses)[:, :3, 1], -poses[:, :3, 1])
    # gl -> mitsuba -> gl -> opencv -> gl
    np.testing.assert_allclose(opencv_to_gl(gl_to_opencv(mitsuba_to_gl(gl_to_mitsuba(poses)))),
                               poses, atol=1e-15)


def test_opencv_projection_matches_ray_pixels(rng):
    """Project world points with K and the OpenCV w2c; the drnerf ray through the projected
    pixel position passes through the point (an independent route through the conventions)."""
    K = Intrinsics(60.0, 60.0, 21.3, 14.8, 40, 30)
    c2w = _roll(look_at([2.0, -3.0, 1.0], [0.0, 0.0, 0.0]), 25.0)
    w2c_cv = np.linalg.inv(gl_to_opencv(c2w))
    pts = rng.uniform(-0.5, 0.5, size=(20, 3))
    cam = pts @ w2c_cv[:3, :3].T + w2c_cv[:3, 3]
    assert np.all(cam[:, 2] > 0)  # in front of the camera
    uv = cam @ K.matrix().T
    px, py = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    o, d = rays_numpy(c2w, K, px, py)
    t = np.sum((pts - o) * d, axis=-1)
    np.testing.assert_allclose(o + t[:, None] * d, pts, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Rays against Mitsuba's perspective sensor
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name,c2w,K", CAMERAS, ids=[c[0] for c in CAMERAS])
def test_rays_match_mitsuba_sensor(name, c2w, K):
    assert _ray_error(c2w, c2w, K) < 1e-5


def test_mirrored_conversion_fails_the_mitsuba_comparison():
    _, c2w, K = CAMERAS[2]  # the rolled camera
    mirrored = c2w @ np.diag([1.0, 1.0, -1.0, 1.0])  # det -1: Mitsuba renders it mirrored
    assert np.linalg.det(gl_to_mitsuba(mirrored)[:3, :3]) == pytest.approx(-1.0)
    assert _ray_error(mirrored, c2w, K) > 0.1
    # the 'forgot the 180 degree turn' conversion (to_world = c2w_gl, flipping only Z)
    wrong = c2w @ np.diag([1.0, 1.0, -1.0, 1.0]) @ np.diag([-1.0, 1.0, -1.0, 1.0])
    assert _ray_error(wrong, c2w, K) > 0.1


@pytest.mark.parametrize("name,c2w,K", CAMERAS, ids=[c[0] for c in CAMERAS])
def test_a_mirrored_camera_has_mitsubas_left_handed_rays(name, c2w, K):
    """A left-handed pose (the first column negated, as a Mitsuba sensor with <scale x="-1"/>
    has) gives through each pixel the ray of Mitsuba's own sensor built from it, and that ray
    is the right-handed camera's through the pixel mirrored about the principal point."""
    from drnerf.camera import is_mirrored

    mirrored = c2w @ np.diag([-1.0, 1.0, 1.0, 1.0])
    assert is_mirrored(mirrored) and not is_mirrored(c2w)
    assert _ray_error(mirrored, mirrored, K) < 1e-5
    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(mirrored, K, i, j)
    flipped = Intrinsics(K.fx, K.fy, K.width - K.cx, K.cy, K.width, K.height)
    o2, d2 = rays_numpy(c2w, flipped, K.width - i, j)
    np.testing.assert_allclose(d, d2, atol=1e-14)
    np.testing.assert_allclose(o, o2, atol=1e-14)


def test_wrong_principal_point_sign_fails_the_mitsuba_comparison():
    _, c2w, K = CAMERAS[4]

    def flipped(c2w_gl, K_):
        d = mitsuba_sensor_dict(c2w_gl, K_)
        d["principal_point_offset_x"] *= -1
        d["principal_point_offset_y"] *= -1
        return d

    assert _ray_error(c2w, c2w, K, dict_fn=flipped) > 0.05


def test_principal_point_offset_is_in_units_of_film_size():
    """Measured: offset (ox, oy) moves the pixel seen along the optical axis from the film
    centre to (W (0.5 - ox), H (0.5 - oy)) pixels, i.e. units of film width and height."""
    K = Intrinsics.from_camera_angle_x(1.0, 40, 20)
    sensor = mi.load_dict({**mitsuba_sensor_dict(np.eye(4), K), "principal_point_offset_x": 0.25,
                           "principal_point_offset_y": 0.1})
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((0.5 - 0.25), (0.5 - 0.1)), mi.Point2f(0.5, 0.5))
    # film position (0.25, 0.4) = pixel position (10, 8) looks straight down the optical axis
    # (the identity GL camera looks down world -Z)
    np.testing.assert_allclose(np.array(ray.d).ravel(), [0.0, 0.0, -1.0], atol=1e-6)
    assert mitsuba_principal_point_offsets(Intrinsics(30.0, 30.0, 10.0, 8.0, 40, 20)) == \
        pytest.approx((0.25, 0.1))


def test_sensor_dict_rejects_non_square_pixels():
    with pytest.raises(ValueError, match="square pixels"):
        mitsuba_sensor_dict(np.eye(4), Intrinsics(10.0, 12.0, 5.0, 5.0, 10, 10))


# ---------------------------------------------------------------------------------------------
# Dr.Jit rays
# ---------------------------------------------------------------------------------------------

def test_rays_for_pixels_across_cameras_match_numpy(rng):
    n, R = 7, 3000
    poses = np.stack([_roll(spherical_pose(a, e, r), roll) for a, e, r, roll in
                      rng.uniform([-180, -60, 2.5, -90], [180, 80, 5, 90], size=(n, 4))])
    Ks = [Intrinsics(f, f, cx, cy, 50, 40) for f, cx, cy in
          rng.uniform([30, 20, 15], [80, 30, 25], size=(n, 3))]
    cams = CameraArrays.from_numpy(poses, Ks)
    idx = rng.integers(0, n, R)
    px, py = rng.uniform(0, 50, R), rng.uniform(0, 40, R)
    o, d = rays_for_pixels(cams, mi.UInt32(idx), mi.Float(px), mi.Float(py))
    o_ref = np.empty((R, 3))
    d_ref = np.empty((R, 3))
    for c in range(n):
        sel = idx == c
        o_ref[sel], d_ref[sel] = rays_numpy(poses[c], Ks[c], px[sel], py[sel])
    np.testing.assert_allclose(np.array(o).T, o_ref, atol=1e-5)
    np.testing.assert_allclose(np.array(d).T, d_ref, atol=1e-5)
    np.testing.assert_allclose(np.array(dr.norm(d)), 1.0, atol=1e-6)
    with pytest.raises(ValueError):
        CameraArrays.from_numpy(poses, Ks[:3])


def test_image_rays_are_row_major_from_the_top_left():
    _, c2w, K = CAMERAS[3]  # non-square, 32 x 18
    o, d = image_rays(c2w, K)
    i, j = np.meshgrid(np.arange(K.width), np.arange(K.height))  # [H, W] -> index j W + i
    o_ref, d_ref = rays_numpy(c2w, K, i.ravel() + 0.5, j.ravel() + 0.5)
    np.testing.assert_allclose(np.array(d).T, d_ref, atol=1e-6)
    np.testing.assert_allclose(np.array(o).T, o_ref, atol=1e-6)
    # row 0 looks up (camera +Y), column 0 looks left (camera -X)
    first = np.array(d)[:, 0] @ c2w[:3, :3]
    assert first[0] < 0 and first[1] > 0


def test_subpixel_positions_are_the_centres_of_an_s_by_s_grid():
    """s = 2: sub-pixels 0..3 of pixel (5, 7) sit at (5¼, 7¼), (5¾, 7¼), (5¼, 7¾), (5¾, 7¾);
    with offsets (0, 1) instead of ½ the first one spans (5, 7.5)."""
    import mitsuba as mi

    from drnerf.camera import subpixel_positions

    px, py = subpixel_positions(mi.UInt32(5), mi.UInt32(7), mi.UInt32([0, 1, 2, 3]), 2)
    np.testing.assert_allclose(np.asarray(px), [5.25, 5.75, 5.25, 5.75])
    np.testing.assert_allclose(np.asarray(py), [7.25, 7.25, 7.75, 7.75])
    px, py = subpixel_positions(mi.UInt32(5), mi.UInt32(7), mi.UInt32(0), 2, 0.0, 1.0)
    np.testing.assert_allclose([px[0], py[0]], [5.0, 7.5])
