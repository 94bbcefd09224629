"""Robust 2-D estimators on synthetic match sets with known motion and outliers."""
import math

import cv2
import numpy as np
import pytest

from companion.core.odometry.estimators import (apply, clustered_similarity, estimate, fit_similarity_ls,
                                           magsac_similarity, ransac_similarity)
from companion.core.odometry.geometry2d import decompose_plane_homography, rotmat


def similarity(s, deg, tx, ty):
    a = math.radians(deg)
    return np.array([[s * math.cos(a), -s * math.sin(a), tx], [s * math.sin(a), s * math.cos(a), ty],
                     [0, 0, 1.0]])


def match_set(M, n=400, outliers=0.5, noise=0.3, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.uniform([0, 0], [640, 480], (n, 2))
    dst = apply(M, src) + rng.normal(0, noise, (n, 2))
    k = int(round(outliers * n))
    bad = rng.choice(n, k, replace=False)
    dst[bad] = rng.uniform([0, 0], [640, 480], (k, 2))
    truth = np.ones(n, bool)
    truth[bad] = False
    return src, dst, truth


def corner_error(M_est, M):
    c = np.array([[0, 0], [640, 0], [0, 480], [640, 480], [320, 240]], float)
    return float(np.abs(apply(M_est, c) - apply(M, c)).max())


def test_ls_similarity_exact():
    M = similarity(1.07, -12.0, 33.0, -7.5)
    src = np.random.default_rng(1).uniform(0, 500, (20, 2))
    assert corner_error(fit_similarity_ls(src, apply(M, src)), M) < 1e-9


@pytest.mark.parametrize("method", ["clustered", "ransac", "magsac"])
def test_estimators_find_motion_with_half_outliers(method):
    M = similarity(1.04, 5.0, 25.0, -40.0)
    src, dst, truth = match_set(M, outliers=0.5, seed=3)
    prior = similarity(1.04, 5.3, 0.0, 0.0)      # scale/rotation predicted, translation not
    fit = estimate(method, src, dst, 2.0, prior)
    assert fit.ok
    assert corner_error(fit.M, M) < 0.3
    found = fit.inliers
    assert (found & truth).sum() >= 0.95 * truth.sum()
    assert (found & ~truth).sum() <= 0.03 * (~truth).sum() + 2


def test_clustered_handles_70_percent_outliers():
    M = similarity(0.93, -8.0, -60.0, 18.0)
    src, dst, truth = match_set(M, n=500, outliers=0.7, seed=5)
    prior = similarity(0.935, -7.6, 0.0, 0.0)
    fit = clustered_similarity(src, dst, 2.0, prior)
    assert fit.ok and corner_error(fit.M, M) < 0.3
    assert (fit.inliers & truth).sum() >= 0.95 * truth.sum()
    # without any prior, a pure translation with 70 % outliers
    M2 = similarity(1.0, 0.0, 47.0, -21.0)
    src, dst, truth = match_set(M2, n=500, outliers=0.7, seed=6)
    fit2 = clustered_similarity(src, dst, 2.0)
    assert fit2.ok and corner_error(fit2.M, M2) < 0.3


def test_estimators_fail_cleanly_on_noise_only():
    rng = np.random.default_rng(9)
    src = rng.uniform(0, 640, (200, 2))
    dst = rng.uniform(0, 640, (200, 2))
    for fn in (clustered_similarity, ransac_similarity, magsac_similarity):
        fit = fn(src, dst, 2.0, None, 25)
        assert not fit.ok or fit.n_inliers < 25
    assert not clustered_similarity(src[:1], dst[:1]).ok


def test_decompose_plane_homography_recovers_motion():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    R = rotmat([0.01, -0.02, 0.3])
    t_over_d = np.array([0.1, -0.05, 0.2])
    n = np.array([0.0, 0.0, 1.0])
    H = K @ (R + np.outer(t_over_d, n)) @ np.linalg.inv(K)
    A = np.linalg.inv(K) @ (H * 3.7) @ K          # any scale
    R2, t2, lam = decompose_plane_homography(A, n)
    assert np.abs(R2 - R).max() < 1e-9
    assert np.abs(t2 - t_over_d).max() < 1e-9



def test_homography_ls_recovers_the_true_homography_and_rejects_degenerate_sets():
    """fit_homography_ls on noisy correspondences lands near the true homography (corner error
    well under the noise once averaged over many points); too few, coincident or collinear
    points give None instead of a finite but meaningless matrix."""
    from companion.core.odometry.estimators import fit_homography_ls
    rng = np.random.default_rng(5)
    corners = np.array([[0, 0], [640, 0], [0, 480], [640, 480], [320, 240]], float)
    for _ in range(40):
        n = int(rng.integers(60, 300))
        src = rng.uniform([0, 0], [640, 480], (n, 2))
        H = np.array([[1 + rng.normal(0, .05), rng.normal(0, .05), rng.normal(0, 30)],
                      [rng.normal(0, .05), 1 + rng.normal(0, .05), rng.normal(0, 30)],
                      [rng.normal(0, 2e-4), rng.normal(0, 2e-4), 1.0]])
        sigma = float(rng.choice([0.05, 0.5]))
        dst = apply(H, src) + rng.normal(0, sigma, src.shape)
        H_fit = fit_homography_ls(src, dst)
        assert H_fit is not None and H_fit[2, 2] == 1.0
        assert np.abs(apply(H_fit, corners) - apply(H, corners)).max() < 12 * sigma
        # the least-squares optimum of the transfer error: no worse than OpenCV's DLT + LM
        H_cv, _ = cv2.findHomography(src, dst, 0)
        rms = lambda M: float(np.sqrt(np.mean(((apply(M, src) - dst) ** 2).sum(1))))
        assert rms(H_fit) <= rms(H_cv / H_cv[2, 2]) * (1 + 1e-9)
    src = rng.uniform([0, 0], [640, 480], (50, 2))               # exact data: exact answer
    H = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [2e-4, -1e-4, 1.0]])
    assert np.abs(fit_homography_ls(src, apply(H, src)) - H).max() < 1e-9
    assert fit_homography_ls(np.zeros((10, 2)), np.zeros((10, 2))) is None     # coincident
    assert fit_homography_ls(np.zeros((7, 2)), np.zeros((7, 2))) is None       # too few
    line = np.stack([np.linspace(0, 600, 20), np.linspace(10, 400, 20)], 1)
    assert fit_homography_ls(line, line + 3.0) is None                          # collinear
    # all points but one on a line: spread in two directions, yet no homography (the
    # Gauss-Newton step's matrix is singular: it raised LinAlgError out of the VO's fit)
    one_off = np.array([[10.0 * i, 0.0] for i in range(8)] + [[30.0, 40.0]])
    assert fit_homography_ls(one_off, one_off + 1.0) is None


def test_decomposition_kernel_equals_svd_path():
    """The numba polar-iteration decomposition gives the SVD path's R, t, lam (any scale/sign)."""
    from companion.core.odometry.geometry2d import _decompose_nb, _decompose_np
    rng = np.random.default_rng(2)
    for _ in range(200):
        R0 = rotmat(rng.normal(0, 0.2, 3))
        n = np.array([0, 0, 1.0]) + rng.normal(0, 0.05, 3)
        A = (R0 + np.outer(rng.normal(0, 0.2, 3), n / np.linalg.norm(n))) * rng.uniform(0.5, 2)
        A = A * rng.choice([-1, 1]) + rng.normal(0, 1e-3, (3, 3))
        R1, t1 = np.empty((3, 3)), np.empty(3)
        l1 = _decompose_nb(np.ascontiguousarray(A), np.ascontiguousarray(n), R1, t1)
        assert np.isfinite(l1), "the kernel fell back (NaN) on a well-conditioned case"
        R2, t2, l2 = _decompose_np(A, n)
        assert np.abs(R1 - R2).max() < 1e-12 and np.abs(t1 - t2).max() < 1e-12 and abs(l1 - l2) < 1e-12
    # degenerate input: no exception, the public function answers like the numpy path (non-finite)
    for A, n in ((np.zeros((3, 3)), np.array([0, 0, 1.0])), (np.eye(3), np.zeros(3))):
        R, t, lam = decompose_plane_homography(A, n)
        assert not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.isfinite(lam))


def test_clustered_kernel_equals_the_numpy_path():
    """clustered_similarity's numba kernel (_clustered_py) gives the numpy path's fit bit for bit:
    the same M, inliers, residual and hypothesis count, on outlier-rich sets, projective priors,
    a few points, and sets that fail."""
    from companion.core.odometry import estimators as E
    if E._clustered_nb is None:
        pytest.skip("no numba")
    rng = np.random.default_rng(4)
    for k in range(150):
        n = int(rng.integers(3, 400))
        M = similarity(rng.uniform(0.9, 1.1), rng.uniform(-10, 10), *rng.uniform(-50, 50, 2))
        src, dst, _ = match_set(M, n, rng.uniform(0, 0.9), 0.5, seed=k)
        P = similarity(M[0, 0] and rng.uniform(0.95, 1.05), rng.uniform(-12, 12), 0, 0)
        if k % 3 == 0:
            P[2, :2] = rng.normal(0, 1e-5, 2)
        mi = int(rng.integers(3, 12))
        b = max(2.0 * 2.0, 1.0)
        got = clustered_similarity(src, dst, 2.0, P, mi)
        want = E._clustered_np(src, dst, P, b, 2.0, P, mi)
        assert got.ok == want.ok and got.hypotheses == want.hypotheses
        assert np.array_equal(got.inliers, want.inliers)
        if want.ok:
            assert np.array_equal(got.M, want.M) and got.residual_px == want.residual_px


def test_homography_kernel_equals_its_python_form():
    """The numba homography LS (structural zeros of the design rows left out) equals the same
    function run as Python, and recovers a known homography."""
    from companion.core.odometry import estimators as E
    rng = np.random.default_rng(5)
    H = np.array([[1.02, 0.03, 12.0], [-0.02, 0.99, -7.0], [2e-5, -1e-5, 1.0]])
    for n in (8, 32, 300):
        src = rng.uniform([0, 0], [640, 480], (n, 2))
        dst = apply(H, src)
        got = E.fit_homography_ls(src, dst)
        assert np.allclose(got, H, rtol=1e-6, atol=1e-9)
        noisy = dst + rng.normal(0, 0.5, (n, 2))
        assert np.allclose(E.fit_homography_ls(src, noisy), E._homography_py(src, noisy, 2) /
                           E._homography_py(src, noisy, 2)[2, 2], rtol=1e-9, atol=1e-12)
