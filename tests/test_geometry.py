"""Camera geometry and perspective correction against closed-form projections (Camera.project)."""
import math

import cv2
import numpy as np
import pytest

from companion.config import Config
from companion.core.geometry import (Camera, Rectifier, apply_homography, distort_pixels, nadir_pixels_to_ned,
                                ned_to_nadir_pixels, paper_homography, rectifying_homography,
                                undistort_pixels, virtual_camera, wrap_pi)
from companion.core.types import Attitude

CAM = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
DIST = Camera(640, 480, 505.0, 498.0, 323.0, 236.0, dist=(-0.28, 0.09, 0.0008, -0.0006, -0.012))
D = math.radians


def _ground_points(n, pos, half=12.0, seed=0):
    g = np.random.default_rng(seed)
    xy = g.uniform(-half, half, (n, 2)) + pos[:2]
    return np.c_[xy, np.zeros(n)]


def _visible(uv, cam, z):
    return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] <= cam.height - 1)


@pytest.mark.parametrize("mount", [(0, 0, 0), (2.0, -7.0, 90.0), (0.0, 12.0, 3.0)])
@pytest.mark.parametrize("derotate", [False, True])
@pytest.mark.parametrize("scale", [1.0, 0.6])
def test_homography_matches_projection_of_ground_points(mount, derotate, scale):
    cam = Camera(640, 480, 510.0, 495.0, 330.2, 228.7, mount=mount)
    virt = virtual_camera(cam, scale, size=(800, 600))
    g = np.random.default_rng(1)
    for _ in range(10):
        roll, pitch = g.uniform(-D(30), D(30), 2)
        yaw = g.uniform(-math.pi, math.pi)
        pos = np.array([g.uniform(-50, 50), g.uniform(-50, 50), -g.uniform(5, 120)])
        P = _ground_points(400, pos, half=2 * -pos[2])
        uv, z = cam.project(P, pos, roll, pitch, yaw)
        vis = _visible(uv, cam, z)
        assert vis.sum() > 20
        H = rectifying_homography(cam, roll, pitch, yaw if derotate else None, virt)
        qv, zv = virt.project(P[vis], pos, 0.0, 0.0, 0.0 if derotate else yaw)
        err = np.linalg.norm(apply_homography(H, uv[vis]) - qv, axis=1)
        assert err.max() < 1e-6


def test_identity_at_level_attitude():
    for yaw in (None, 0.0):
        H = rectifying_homography(CAM, 0.0, 0.0, yaw)
        np.testing.assert_allclose(H, np.eye(3), atol=1e-12)
    # the default virtual camera has its principal point at the image centre == CAM's
    np.testing.assert_allclose(rectifying_homography(CAM, 0.0, 0.0, None, virtual_camera(CAM)), np.eye(3),
                               atol=1e-12)
    # heading-up output does not depend on yaw
    H1 = rectifying_homography(CAM, 0.1, -0.2, None)
    H2 = rectifying_homography(Camera(640, 480, 500.0, 500.0, 319.5, 239.5), 0.1, -0.2, None)
    np.testing.assert_allclose(H1, H2)


def test_mount_offset_behaves_like_vehicle_attitude():
    pitched = Camera(640, 480, 500.0, 500.0, 319.5, 239.5, mount=(0.0, 10.0, 0.0))
    # a +10 deg mount pitch looks like a vehicle pitched up by 10 deg ...
    np.testing.assert_allclose(rectifying_homography(pitched, 0.0, 0.0, None, CAM),
                               rectifying_homography(CAM, 0.0, D(10), None, CAM), atol=1e-12)
    # ... and is cancelled by the vehicle pitching down 10 deg
    np.testing.assert_allclose(rectifying_homography(pitched, 0.0, D(-10), None, CAM), np.eye(3), atol=1e-12)
    # a 90 deg mount yaw rotates the image by 90 deg: the nose direction moves to image right
    yawed = Camera(640, 480, 500.0, 500.0, 319.5, 239.5, mount=(0.0, 0.0, 90.0))
    H = rectifying_homography(yawed, 0.0, 0.0, None, CAM)
    q = apply_homography(H, np.array([[319.5, 239.5 - 100.0]]))   # 100 px toward the camera's top
    np.testing.assert_allclose(q, [[319.5 + 100.0, 239.5]], atol=1e-9)


def test_distortion_round_trip_and_fold_guard():
    g = np.random.default_rng(2)
    uv = np.c_[g.uniform(0, 639, 500), g.uniform(0, 479, 500)]
    und = undistort_pixels(DIST, uv)
    np.testing.assert_allclose(distort_pixels(DIST, und), uv, atol=1e-8)
    # undistorted pixels agree with Camera.project without/with distortion
    pos = np.array([0.0, 0.0, -15.0])
    P = _ground_points(300, pos, 15)
    raw, z = DIST.project(P, pos, 0.1, -0.05, 0.3)
    ideal, _ = DIST.project(P, pos, 0.1, -0.05, 0.3, distort=False)
    vis = _visible(raw, DIST, z)
    np.testing.assert_allclose(undistort_pixels(DIST, raw[vis]), ideal[vis], atol=1e-7)


@pytest.mark.parametrize("cam", [CAM, DIST], ids=["pinhole", "distorted"])
def test_rectifier_maps_land_on_projected_ground_points(cam):
    rect = Rectifier(cam, virtual_camera(cam, 0.8))
    virt = rect.virtual
    att = Attitude(D(13.0), D(-8.0), 2.0)
    pos = np.array([5.0, -3.0, -15.0])
    mx, my, mk = rect.maps(att, step=1)                   # exact at every pixel
    mx4, my4, _ = rect.maps(att)                          # default: exact every 4 px, bilinear between
    # ground points straight under virtual pixel centres
    vv, uu = np.mgrid[0:virt.height:7, 0:virt.width:7]
    q = np.c_[uu.ravel(), vv.ravel()].astype(float)
    ne = nadir_pixels_to_ned(virt, q, 15.0, att.yaw)
    P = np.c_[ne + pos[:2], np.zeros(len(ne))]
    raw, z = cam.project(P, pos, att.roll, att.pitch, att.yaw)
    inside = _visible(raw, cam, z)
    valid = mk[vv.ravel(), uu.ravel()] > 0
    assert valid.sum() > 1000
    assert not np.any(valid & ~inside)                    # the mask never claims a point outside
    m = np.c_[mx[vv.ravel(), uu.ravel()], my[vv.ravel(), uu.ravel()]]
    err = np.linalg.norm(m[valid] - raw[valid], axis=1)
    assert err.max() < 1e-3                               # float32 maps
    m4 = np.c_[mx4[vv.ravel(), uu.ravel()], my4[vv.ravel(), uu.ravel()]]
    assert np.linalg.norm(m4[valid] - raw[valid], axis=1).max() < 0.02


def _textured(shape, seed=3):
    g = np.random.default_rng(seed)
    img = g.uniform(0, 255, (shape[0] // 8 + 1, shape[1] // 8 + 1)).astype(np.float32)
    img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


@pytest.mark.parametrize("cam", [CAM, DIST], ids=["warp", "remap"])
def test_rectify_restores_the_nadir_image(cam):
    """Synthesise a tilted frame from a nadir texture, rectify it back, compare pixel values."""
    rect = Rectifier(cam, virtual_camera(cam, 0.7))
    virt = rect.virtual
    att = Attitude(D(-11.0), D(14.0), 0.7)
    nadir = _textured((virt.height, virt.width))
    H = rect.homography(att)
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    und = undistort_pixels(cam, np.c_[uu.ravel(), vv.ravel()].astype(float))
    q = apply_homography(H, und).astype(np.float32)
    frame = cv2.remap(nadir, q[:, 0].reshape(cam.height, cam.width), q[:, 1].reshape(cam.height, cam.width),
                      cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    out = rect.rectify(np.clip(frame, 0, 255).astype(np.uint8), att)
    assert out.image.shape == (virt.height, virt.width) and out.image.dtype == np.uint8
    assert out.mask.dtype == np.uint8 and set(np.unique(out.mask)) <= {0, 255}
    m = out.mask > 0
    assert m.mean() > 0.3
    diff = np.abs(out.image.astype(np.float32) - nadir)[m]
    assert diff.mean() < 1.5 and np.percentile(diff, 99) < 6
    assert np.all(out.image[~m][:10] >= 0)
    # outside the real image's footprint the mask is 0
    assert out.mask[0, 0] == 0 or out.mask[-1, -1] == 0


def test_mask_is_eroded():
    att = Attitude(D(5.0), D(5.0), 0.0)
    a = Rectifier(CAM, virtual_camera(CAM, 0.7), mask_erode_px=0).rectify(np.zeros((480, 640), np.uint8), att)
    b = Rectifier(CAM, virtual_camera(CAM, 0.7), mask_erode_px=2).rectify(np.zeros((480, 640), np.uint8), att)
    assert np.all(b.mask <= a.mask)
    assert (a.mask > 0).sum() > (b.mask > 0).sum() > 0.9 * (a.mask > 0).sum()


def test_cache_reuses_maps_within_tolerance():
    rect = Rectifier(DIST, cache_tol_deg=0.01)
    img = np.zeros((480, 640), np.uint8)
    a = rect.rectify(img, Attitude(0.1, 0.05, 1.0))
    b = rect.rectify(img, Attitude(0.1 + D(0.005), 0.05, 2.0))     # yaw ignored when heading-up
    c = rect.rectify(img, Attitude(0.1 + D(0.05), 0.05, 2.0))
    assert not a.cache_hit and b.cache_hit and not c.cache_hit
    north = Rectifier(DIST, derotate_yaw=True)
    north.rectify(img, Attitude(0.0, 0.0, math.pi - 1e-6))
    assert north.rectify(img, Attitude(0.0, 0.0, -math.pi + 1e-6)).cache_hit    # yaw wrap
    assert not north.rectify(img, Attitude(0.0, 0.0, 0.5)).cache_hit


def test_paper_formulation_is_displaced_by_f_sin_angle():
    """The paper's K_r principal-point shift comes on top of the rotation: offset ~ f sin(angle)."""
    roll, pitch = D(10.0), D(-6.0)
    pos = np.array([0.0, 0.0, -15.0])
    P = _ground_points(300, pos, 10)
    uv, z = CAM.project(P, pos, roll, pitch, 0.3)
    qv, _ = CAM.project(P, pos, 0.0, 0.0, 0.3)
    vis = _visible(uv, CAM, z)
    d = apply_homography(paper_homography(CAM, roll, pitch), uv[vis]) - qv[vis]
    assert np.linalg.norm(d, axis=1).mean() > 0.5 * 500 * math.hypot(math.sin(roll), math.sin(pitch))
    # without the shift the paper's R equals the exact rotation; only the (w/2, h/2) principal
    # point (half a pixel from CAM's, used on both sides so it mostly cancels) remains
    d0 = np.linalg.norm(apply_homography(paper_homography(CAM, roll, pitch, principal_shift=False), uv[vis])
                        - qv[vis], axis=1)
    assert 1e-3 < d0.max() < 0.2
    np.testing.assert_allclose(rectifying_homography(CAM, roll, pitch, method="paper"),
                               paper_homography(CAM, roll, pitch))


def test_nadir_pixel_ground_helpers():
    v = virtual_camera(CAM)
    # docstring example
    np.testing.assert_allclose(nadir_pixels_to_ned(v, [[319.5, 189.5]], 10.0, 0.0), [[1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(nadir_pixels_to_ned(v, [[319.5, 189.5]], 10.0, math.pi / 2), [[0.0, 1.0]],
                               atol=1e-12)
    np.testing.assert_allclose(nadir_pixels_to_ned(v, [[369.5, 239.5]], 10.0, 0.0), [[0.0, 1.0]], atol=1e-12)
    g = np.random.default_rng(4)
    uv = np.c_[g.uniform(0, 639, 50), g.uniform(0, 479, 50)]
    for yaw in (0.0, 1.2, -2.9):
        ne = nadir_pixels_to_ned(v, uv, 23.0, yaw)
        np.testing.assert_allclose(ned_to_nadir_pixels(v, ne, 23.0, yaw), uv, atol=1e-9)
        # agrees with the virtual camera's own projection at that heading
        pos = np.array([4.0, -2.0, -23.0])
        q, _ = v.project(np.c_[ne + pos[:2], np.zeros(50)], pos, 0.0, 0.0, yaw)
        np.testing.assert_allclose(q, uv, atol=1e-9)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="fx = 0"):
        Camera(640, 480, 0.0, 500.0, 319.5, 239.5)
    with pytest.raises(ValueError, match="roll = nan"):
        rectifying_homography(CAM, float("nan"), 0.0)
    with pytest.raises(ValueError, match="pitch = inf"):
        rectifying_homography(CAM, 0.0, float("inf"))
    with pytest.raises(ValueError, match="method = 'fancy'"):
        rectifying_homography(CAM, 0.0, 0.0, method="fancy")
    with pytest.raises(ValueError, match="distortion"):
        rectifying_homography(CAM, 0.0, 0.0, virtual=DIST)
    rect = Rectifier(CAM)
    with pytest.raises(ValueError, match=r"shape = \(240, 320\).*\(480, 640\)"):
        rect.rectify(np.zeros((240, 320), np.uint8), Attitude(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="float32"):
        rect.rectify(np.zeros((480, 640), np.float32), Attitude(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="shape = \\(480, 640, 3\\)"):
        rect.rectify(np.zeros((480, 640, 3), np.uint8), Attitude(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="attitude.pitch = nan"):
        rect.rectify(np.zeros((480, 640), np.uint8), Attitude(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="altitude = -1"):
        nadir_pixels_to_ned(virtual_camera(CAM), [[0.0, 0.0]], -1.0, 0.0)
    with pytest.raises(ValueError, match="scale = 0"):
        virtual_camera(CAM, 0.0)


def test_from_config():
    cfg = Config().replace(camera={"dist": (-0.2, 0.05, 0.0, 0.0, 0.0)},
                           rectify={"canvas_scale": 0.5, "derotate_yaw": True, "method": "paper"})
    rect = Rectifier.from_config(cfg)
    assert rect.method == "paper" and rect.derotate_yaw
    assert rect.virtual.fx == pytest.approx(250.0) and not rect.virtual.distorted
    assert rect.camera.dist[0] == pytest.approx(-0.2)


def test_polygon_mask_agrees_with_per_pixel_validity():
    for cam in (CAM, DIST):
        rect = Rectifier(cam, virtual_camera(cam, 0.7), mask_erode_px=1)
        att = Attitude(D(17.0), D(-12.0), 0.0)
        out = rect.rectify(np.zeros((480, 640), np.uint8), att)
        _, _, exact = rect.maps(att, step=1)
        assert not np.any((out.mask > 0) & (exact == 0))           # never claims an invalid pixel
        lost = ((exact > 0) & (out.mask == 0)).sum()
        perimeter = 2 * (rect.virtual.width + rect.virtual.height)
        assert lost < 3 * perimeter                                 # only a thin border band


def test_post_homography_composes_in_the_same_warp():
    att = Attitude(D(8.0), D(-5.0), 0.0)
    g = np.random.default_rng(5)
    img = cv2.GaussianBlur(g.integers(0, 256, (480, 640), dtype=np.uint8), (0, 0), 2.0)
    V = np.array([[0.98, -0.17, 40.0], [0.17, 0.98, -25.0], [0.0, 0.0, 1.0]])     # rotate + shift
    for cam in (CAM, DIST):
        rect = Rectifier(cam, virtual_camera(cam, 0.8))
        plain = rect.rectify(img, att)
        both = rect.rectify(img, att, post=V)
        assert not both.cache_hit and rect.rectify(img, att, post=V).cache_hit
        np.testing.assert_allclose(both.H, V @ plain.H)
        ref = cv2.warpPerspective(plain.image, V, (plain.image.shape[1], plain.image.shape[0]))
        refm = cv2.warpPerspective(plain.mask, V, (plain.image.shape[1], plain.image.shape[0]),
                                   flags=cv2.INTER_NEAREST)
        m = (both.mask > 0) & (cv2.erode(refm, np.ones((5, 5), np.uint8)) > 0)
        assert m.mean() > 0.3
        assert np.abs(both.image.astype(int) - ref.astype(int))[m].mean() < 2.0
    with pytest.raises(ValueError, match="post"):
        rect.rectify(img, att, post=np.eye(2))


def test_horizon_in_view_falls_back_to_per_pixel_map():
    """Pitched 70 deg the top of the frame sees the sky: no polygon exists; the per-pixel map
    path must still give a correct mask (no ray behind the camera is sampled)."""
    rect = Rectifier(CAM, virtual_camera(CAM, 0.25, size=(800, 800)))
    att = Attitude(0.0, D(70.0), 0.0)
    img = np.full((480, 640), 200, np.uint8)
    out = rect.rectify(img, att)
    assert rect._entry["mode"] == "remap"
    m = out.mask > 0
    assert 0.01 < m.mean() < 0.9
    assert np.all(out.image[m] == 200)
    _, _, exact = rect.maps(att, step=1)
    assert not np.any(m & (exact == 0))


def test_wrap_pi_scalars_and_arrays():
    assert wrap_pi(0.5) == 0.5
    assert wrap_pi(math.pi) == -math.pi                     # [-pi, pi)
    assert abs(wrap_pi(3 * math.pi / 2) + math.pi / 2) < 1e-12
    assert abs(wrap_pi(-7.0) - (-7.0 + 2 * math.pi)) < 1e-12
    a = np.array([-10.0, -math.pi, 0.0, 4.0, 100.0])
    w = wrap_pi(a)
    assert w.shape == a.shape and np.all((w >= -math.pi) & (w < math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_rectifier_homography_is_rectifying_homographys():
    """The Rectifier's per-frame homography (constant factors made once) is
    rectifying_homography's bit for bit, with and without yaw de-rotation and a mount."""
    from companion.core.geometry import rectifying_homography, virtual_camera
    rng = np.random.default_rng(7)
    cam = Camera(640, 480, 510.0, 505.0, 321.0, 238.0, mount=(1.0, -2.0, 3.0))
    for derotate in (True, False):
        r = Rectifier(cam, virtual_camera(cam, 1.1), derotate_yaw=derotate)
        for _ in range(50):
            roll, pitch, yaw = rng.uniform(-0.5, 0.5, 3)
            key = r._key_of(Attitude(roll, pitch, yaw))
            want = rectifying_homography(cam, roll, pitch, yaw if derotate else None, r.virtual)
            assert np.array_equal(r._build(key)["H"], want)
