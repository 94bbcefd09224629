"""Keyframe VO on short synthetic flights over a textured plane (companion.core.odometry.synthetic):
accuracy, hover without new keyframes, bad input, recovery, baseline."""
import math

import numpy as np
import pytest

from companion.config import Config
from companion.core.geometry import Camera
from companion.core.odometry import VisualOdometry
from companion.core.odometry.baseline import BaselineOdometry
from companion.core.odometry.synthetic import PlanarWorld, make_flight, procedural_texture
from companion.core.types import Attitude, Status


@pytest.fixture(scope="module")
def world():
    return PlanarWorld(procedural_texture(1536, seed=4), 0.05)


def cfg(**odo):
    return Config().replace(odometry=odo) if odo else Config()


def run(vo, seq):
    p0 = seq[0].truth_pos
    out = []
    for s in seq:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
        truth = s.truth_pos - p0
        truth[2] = s.truth_pos[2]           # z = -altitude above the (flat) ground
        out.append((e, truth))
    return out


def path_length(seq):
    return sum(float(np.linalg.norm(seq[i + 1].truth_pos[:2] - seq[i].truth_pos[:2]))
               for i in range(len(seq) - 1))


@pytest.mark.parametrize("tracker", ["klt", "surf"])
def test_line_with_turning_yaw_reaches_accuracy(world, tracker):
    c = cfg(tracker=tracker)
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 150, cam, world, seed=1, speed=6.0, altitude=22.0, tilt_deg=6.0,
                      yaw_rate_dps=8.0, climb_m=4.0)
    res = run(VisualOdometry(c, cam), seq)
    assert all(e.status.has_position for e, _ in res)
    e, truth = res[-1]
    err = float(np.linalg.norm(e.position[:2] - truth[:2]))
    assert err < 0.004 * path_length(seq)             # < 0.4 % of ~30 m with clean telemetry
    assert abs(e.position[2] - truth[2]) < 0.1          # altitude follows the climb
    yaw_true = seq[-1].truth_att.yaw
    assert abs(math.remainder(e.yaw - yaw_true, 2 * math.pi)) < math.radians(0.3)
    assert sum(e.keyframe for e, _ in res) >= 2         # it did move through keyframes
    cov = e.covariance
    assert cov.shape == (21,) and cov[0] > 0 and cov[6] > 0 and cov[11] > 0


def test_hover_with_wobble_climb_and_noisy_late_attitude(world):
    c = cfg(detector="orb", tracker="klt")
    cam = Camera.from_config(c.camera)
    seq = make_flight("hover", 240, cam, world, seed=2, altitude=20.0, tilt_deg=5.0, climb_m=8.0,
                      att_noise_deg=0.25, att_lag_s=0.01, alt_noise=0.03)
    res = run(VisualOdometry(c, cam), seq)
    assert sum(e.keyframe for e, _ in res) == 1         # only the first frame
    errs = [float(np.linalg.norm(e.position[:2] - t[:2])) for e, t in res]
    assert errs[-1] < 0.05
    # telemetry passed through would be off by ~ altitude x 0.25 deg x sqrt(2) ~ 0.1 m
    off = VisualOdometry(cfg(detector="orb", tracker="klt", tilt={"from_image": False}), cam)
    res_off = run(off, seq)
    errs_off = [float(np.linalg.norm(e.position[:2] - t[:2])) for e, t in res_off]
    assert np.sqrt(np.mean(np.square(errs))) < 0.6 * np.sqrt(np.mean(np.square(errs_off)))


def test_klt_hover_through_exposure_steps_keeps_one_keyframe(world):
    # exposure gain/offset steps with clipping (x1.15 + 8) biased LK on weak texture in the first
    # pass (tracks lost, new keyframes in the hover); the band-passed images must keep them
    c = cfg(detector="orb", tracker="klt")
    cam = Camera.from_config(c.camera)
    seq = make_flight("hover", 150, cam, world, seed=5, altitude=25.0, tilt_deg=5.0,
                      att_noise_deg=0.25, att_lag_s=0.01, alt_noise=0.03, exposure_steps=True,
                      pixel_noise=2.0)
    res = run(VisualOdometry(c, cam), seq)
    assert all(e.status.has_position for e, _ in res)
    assert sum(e.keyframe for e, _ in res) == 1
    inl = [e.inliers for e, _ in res[1:]]
    assert min(inl) > 0.6 * max(inl)                    # no collapse at the steps
    errs = [float(np.linalg.norm(e.position[:2] - t[:2])) for e, t in res]
    assert max(errs) < 0.05


def test_rangefinder_glitch_does_not_jump(world):
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 90, cam, world, seed=3, speed=5.0, altitude=25.0, glitch_every=13,
                      alt_noise=0.05)
    res = run(VisualOdometry(c, cam), seq)
    errs = [float(np.linalg.norm(e.position - t)) for e, t in res]
    assert max(errs) < 0.3
    assert any("glitch" in e.message for e, _ in res)


def test_bad_inputs_give_status_and_no_jump(world):
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 40, cam, world, seed=5, speed=4.0)
    vo = VisualOdometry(c, cam)
    for s in seq[:20]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    good = e.position.copy()
    s = seq[20]
    cases = [
        (np.zeros((480, 640), np.uint8), s.t, s.attitude, s.altitude, Status.BLANK),
        (np.full((480, 640), 128, np.uint8), s.t, s.attitude, s.altitude, Status.BLANK),
        (np.zeros((100, 100), np.uint8), s.t, s.attitude, s.altitude, Status.BAD_FRAME),
        (s.frame.astype(np.float32) * np.nan, s.t, s.attitude, s.altitude, Status.BAD_FRAME),
        (None, s.t, s.attitude, s.altitude, Status.BAD_FRAME),
        (s.frame, s.t, None, s.altitude, Status.NO_ATTITUDE),
        (s.frame, s.t, Attitude(float("nan"), 0.0, 0.0), s.altitude, Status.NO_ATTITUDE),
        (s.frame, s.t, s.attitude, 0.0, Status.BAD_ALTITUDE),
        (s.frame, s.t, s.attitude, -3.0, Status.BAD_ALTITUDE),
        (s.frame, s.t, s.attitude, float("nan"), Status.BAD_ALTITUDE),
        (s.frame, seq[5].t, s.attitude, s.altitude, Status.BAD_TIME),
        (s.frame, float("nan"), s.attitude, s.altitude, Status.BAD_TIME),
    ]
    for frame, t, att, alt, want in cases:
        e = vo.process(frame, t, att, alt)
        assert e.status is want, (want, e.status, e.message)
        assert e.message
        assert not e.status.has_position
        assert np.allclose(e.position, good)
    # tracking continues against the same keyframe, no reset
    p0 = seq[0].truth_pos
    for s in seq[20:]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
        assert e.status is Status.OK
    assert e.reset_counter == 0
    assert np.linalg.norm(e.position[:2] - (seq[-1].truth_pos - p0)[:2]) < 0.1


def test_lost_then_recovery_from_last_good_pose(world):
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 30, cam, world, seed=6, speed=4.0)
    vo = VisualOdometry(c, cam)
    for s in seq[:15]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    last = e.position.copy()
    other = PlanarWorld(procedural_texture(1024, seed=99), 0.05)     # somewhere else entirely
    f = other.render(cam, seq[15].truth_pos, seq[15].truth_att)
    e = vo.process(f, seq[15].t, seq[15].attitude, seq[15].altitude)
    assert e.status is Status.LOST and np.allclose(e.position, last)
    e = vo.process(seq[16].frame, seq[16].t, seq[16].attitude, seq[16].altitude)
    assert e.status is Status.INIT and e.keyframe
    assert e.reset_counter == 1
    # re-initialised at the last good pose carried on with its velocity over the two frames
    # without a position, the sigma grown by them (issue 13)
    p0 = seq[0].truth_pos
    assert np.linalg.norm(e.position[:2] - last[:2]) < 6.0 * (seq[16].t - seq[14].t)
    err = e.position[:2] - (seq[16].truth_pos - p0)[:2]
    assert np.all(np.abs(err) < 3.0 * np.sqrt(e.covariance[[0, 6]]))
    e = vo.process(seq[17].frame, seq[17].t, seq[17].attitude, seq[17].altitude)
    assert e.status is Status.OK and e.reset_counter == 1
    # process never raises, whatever it gets
    for junk in ("frame", 3, np.zeros((480, 640, 7), np.uint8)):
        assert vo.process(junk, 99.0, seq[0].attitude, 20.0).status is Status.BAD_FRAME


def test_failed_reinit_tries_do_not_carry_the_pose_on_twice(world):
    """A re-initialisation that finds too few keypoints (status blank) commits nothing: the
    next try dead-reckons from the last good pose over the whole gap once. (Each failed try
    used to move the pose on by the velocity times the gap so far: after 5 tries at 10 fps
    and 4 m/s the re-initialisation was 8 m off, outside its sigma.)"""
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 40, cam, world, seed=6, speed=4.0, fps=10.0)
    vo = VisualOdometry(c, cam)
    for s in seq[:15]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    assert e.status is Status.OK
    other = PlanarWorld(procedural_texture(1024, seed=99), 0.05)     # somewhere else entirely
    f = other.render(cam, seq[15].truth_pos, seq[15].truth_att)
    assert vo.process(f, seq[15].t, seq[15].attitude, seq[15].altitude).status is Status.LOST
    ramp = np.tile(np.linspace(40, 200, cam.width), (cam.height, 1))
    for k, s in enumerate(seq[16:21]):          # not uniform, but without a keypoint
        e = vo.process((ramp + 2 * k).astype(np.uint8), s.t, s.attitude, s.altitude)
        assert e.status is Status.BLANK, (e.status, e.message)
    e = vo.process(seq[21].frame, seq[21].t, seq[21].attitude, seq[21].altitude)
    assert e.status is Status.INIT and e.reset_counter == 1
    p0 = seq[0].truth_pos
    err = e.position[:2] - (seq[21].truth_pos - p0)[:2]
    assert np.linalg.norm(err) < 1.0, err
    assert np.all(np.abs(err) < 3.0 * np.sqrt(e.covariance[[0, 6]]))


@pytest.mark.parametrize("tracker", ["klt", "surf"])
def test_an_attitude_glitch_gets_no_position_and_keeps_the_keyframe(world, tracker):
    """[odometry.tilt] max_disagree_deg: a frame rectified with a roll 6-20 deg off gets no
    position. With SURF matching the points still agree on a motion; the plane homography's
    tilt then shows the error, but fit_motion drops a homography tilted beyond 6 sigma of the
    telemetry (~2 deg) for the similarity -- whose tilt is the telemetry's, so the check used
    to see no disagreement and a 20 deg glitch went out OK, 9 m off at a 0.6 m sigma."""
    c = cfg(tracker=tracker)
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 30, cam, world, seed=3, speed=4.0, fps=10.0, pixel_noise=1.0)
    p0 = seq[0].truth_pos
    for deg in (6.0, 20.0):
        vo = VisualOdometry(c, cam)
        for s in seq[:15]:
            e = vo.process(s.frame, s.t, s.attitude, s.altitude)
        assert e.status is Status.OK
        s, a = seq[15], seq[15].attitude
        e = vo.process(s.frame, s.t, Attitude(a.roll + math.radians(deg), a.pitch, a.yaw),
                       s.altitude)
        assert not e.status.has_position, (deg, e.status, e.position[:2] - (s.truth_pos - p0)[:2])
        if tracker == "surf":
            assert e.status is Status.NO_ATTITUDE, e.message
        for s in seq[16:]:
            e = vo.process(s.frame, s.t, s.attitude, s.altitude)
            assert e.status.has_position
            err = e.position[:2] - (s.truth_pos - p0)[:2]
            assert np.all(np.abs(err) < 3.0 * np.sqrt(e.covariance[[0, 6]])), err
        assert e.reset_counter == (0 if tracker == "surf" else 1)     # surf: the keyframe kept


def test_resume_keeps_its_sigma_through_a_low_altitude_hold(world):
    """VisualOdometry.resume (a restarted service's last pose sent) followed by frames below
    [odometry.low_altitude] min_m (a restart on the ground): the held pose is the resumed one
    with at least its sigma, grown over the gap -- not the origin's 2 m hold sigma (the resumed
    covariance has only its horizontal terms, and the hold replaced it as if there were no
    pose); climbing above, the re-initialisation there is a reset."""
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("hover", 8, cam, world, seed=2, altitude=20.0)
    vo = VisualOdometry(c, cam)
    vo.resume((10.0, -5.0), 25.0, seq[0].t - 2.0)
    for s in seq[:4]:
        e = vo.process(s.frame, s.t, s.attitude, 1.0)
        assert e.status is Status.INIT and np.allclose(e.position[:2], (10.0, -5.0))
        assert np.all(e.covariance[[0, 6]] > 25.0 + (c.odometry.gap_speed_mps * 2.0) ** 2)
    for s in seq[4:]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    assert e.status is Status.OK and e.reset_counter == 1
    assert np.allclose(e.position[:2], (10.0, -5.0), atol=0.5) and np.all(e.covariance[[0, 6]] > 25.0)


def test_a_frozen_camera_sends_no_hover_and_recovers_with_a_reset_and_an_honest_sigma(world):
    """Issue 13: the same image repeated for 2 s while the vehicle flies 5 m/s looked like a
    hover (31 estimates up to 19 m off, outside 3 sigma). Now: status frozen from the first
    repeat, no position; then a re-initialisation (reset_counter + 1) dead-reckoned over the gap
    with a sigma that covers it; every position after it within 3 sigma of the truth."""
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 60, cam, world, seed=7, speed=5.0, fps=10.0, pixel_noise=1.5)
    vo = VisualOdometry(c, cam)
    for s in seq[:20]:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    assert e.status is Status.OK
    held = seq[19].frame
    for s in seq[20:40]:
        e = vo.process(held, s.t, s.attitude, s.altitude)
        assert e.status is Status.FROZEN and not e.status.has_position, e.message
    p0 = seq[0].truth_pos
    out = [vo.process(s.frame, s.t, s.attitude, s.altitude) for s in seq[40:]]
    assert out[0].status is Status.INIT and out[0].reset_counter == 1
    assert all(e.status.has_position and e.reset_counter == 1 for e in out)
    for e, s in zip(out, seq[40:]):
        err = e.position[:2] - (s.truth_pos - p0)[:2]
        assert np.all(np.abs(err) < 3.0 * np.sqrt(e.covariance[[0, 6]])), (err, e.covariance[[0, 6]])


def test_frames_of_noise_are_never_tracked_as_motion(world):
    """Issue 13: KLT stays near its guesses on a frame of noise, and the guesses agree on a
    motion; the photometric check (the view warped back by the fit does not correlate with the
    keyframe) makes such a frame lost instead of sent 8 m off."""
    c = cfg()
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 20, cam, world, seed=9, speed=5.0, fps=10.0, pixel_noise=1.0)
    vo = VisualOdometry(c, cam)
    for s in seq:
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
    assert e.status is Status.OK
    rng = np.random.default_rng(0)
    st = [vo.process(rng.integers(0, 256, s.frame.shape, dtype=np.uint8), s.t + 0.1 * (k + 1),
                     s.attitude, s.altitude).status for k in range(10)]
    assert Status.OK not in st, st


def test_a_hover_with_sensor_noise_is_not_a_frozen_camera(world):
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("hover", 20, cam, world, seed=8, tilt_deg=0.0, pixel_noise=1.0)
    vo = VisualOdometry(c, cam)
    st = [vo.process(s.frame, s.t, s.attitude, s.altitude).status for s in seq]
    assert Status.FROZEN not in st and st[-1] is Status.OK


def test_fixed_step_policy_and_estimators(world):
    cam = Camera.from_config(Config().camera)
    seq = make_flight("line", 40, cam, world, seed=7, speed=5.0)
    res = run(VisualOdometry(cfg(detector="orb", keyframe={"policy": "fixed", "fixed_step": 5}), cam), seq)
    kf = [i for i, (e, _) in enumerate(res) if e.keyframe]
    assert kf[:4] == [0, 5, 10, 15]
    for est in ("ransac", "magsac"):
        res = run(VisualOdometry(cfg(detector="orb", estimator=est), cam), seq)
        e, truth = res[-1]
        assert e.status is Status.OK
        assert np.linalg.norm(e.position[:2] - truth[:2]) < 0.1


def test_baseline_runs(world):
    cam = Camera.from_config(Config().camera)
    seq = make_flight("line", 40, cam, world, seed=8, speed=5.0)
    res = run(BaselineOdometry(Config(), cam), seq)
    assert all(e.status.has_position for e, _ in res)
    e, truth = res[-1]
    assert np.linalg.norm(e.position[:2] - truth[:2]) < 0.02 * path_length(seq)
    assert BaselineOdometry(Config(), cam).process(None, 0.0, None, 1.0).status is Status.BAD_FRAME


def test_partial_rangefinder_glitch_below_the_fraction_gate_is_rejected(world):
    """A reading 10 % off (e.g. a glitch sample interpolated with a good one) passes the 15 %
    fraction gate but not the filter's innovation gate; without it the position jumps."""
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 60, cam, world, seed=3, speed=8.0, altitude=25.0, alt_noise=0.05)
    bad = {25, 41}
    for i in bad:
        seq[i].altitude *= 0.9

    def steps(vo):
        res = run(vo, seq)
        err = np.array([e.position[:2] - t[:2] for e, t in res])
        return np.linalg.norm(np.diff(err, axis=0), axis=1), res

    st, res = steps(VisualOdometry(c, cam))
    flagged = {i for i, (e, _) in enumerate(res) if "rejected" in e.message}
    assert bad <= flagged and len(flagged) <= len(bad) + 2
    st_old, _ = steps(VisualOdometry(c.replace(odometry={"altitude": {"gate_sigma": 0.0}}), cam))
    assert st.max() < 0.1
    assert st_old.max() > 3 * st.max()        # the fraction gate alone lets it through


def test_a_low_range_glitch_at_altitude_is_not_taken_for_the_ground(world):
    """A single reading below min_altitude_m while tracking at 25 m is a rangefinder glitch: it
    must not drop the keyframe and hold the pose (which loses the motion since the keyframe)."""
    c = cfg(detector="orb")
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 50, cam, world, seed=3, speed=8.0, altitude=25.0, alt_noise=0.05)
    for i in (20, 33):
        seq[i].altitude = 0.5 * c.odometry.low_altitude.min_m
    vo = VisualOdometry(c, cam)
    res = run(vo, seq)
    assert not any("held" in e.message for e, _ in res), [e.message for e, _ in res if "held" in e.message]
    assert all(e.status.has_position for e, _ in res)
    err = np.array([e.position[:2] - t[:2] for e, t in res])
    assert np.linalg.norm(np.diff(err, axis=0), axis=1).max() < 0.1
    assert vo.reset_counter == 0


@pytest.mark.parametrize("direction", ["take-off", "landing"])
def test_below_min_altitude_the_pose_is_held_and_tracking_restarts_without_a_jump(world, direction):
    """Lift-off from 0.3 m (and the reverse, a landing): below min_altitude_m the magnified,
    fast-zooming ground is not tracked; the last good pose (the origin before the first) is
    held, and tracking starts/stops there without a jump or a reset."""
    c = cfg()
    oc = c.odometry.low_altitude
    assert oc.min_m > 1.0
    cam = Camera.from_config(c.camera)
    seq = make_flight("hover", 120, cam, world, seed=7, fps=30.0, altitude=0.3, tilt_deg=3.0,
                      climb_m=9.7, alt_noise=0.02, att_noise_deg=0.3, pixel_noise=3.0)
    if direction == "landing":
        frames = [(s.frame, s.attitude, s.altitude, s.truth_pos) for s in reversed(seq)]
        for s, (f, a, h, p) in zip(seq, frames):
            s.frame, s.attitude, s.altitude, s.truth_pos = f, a, h, p
    vo = VisualOdometry(c, cam)
    res = run(vo, seq)
    assert all(e.status.has_position for e, _ in res), [e.message for e, _ in res]
    assert vo.reset_counter == 0
    low = [i for i, s in enumerate(seq) if s.altitude < oc.min_m]
    high = [i for i, s in enumerate(seq) if s.altitude >= oc.min_m]
    assert len(low) >= 10 and len(high) >= 60
    for i in low:
        e, _ = res[i]
        assert "held" in e.message
        assert abs(-e.position[2] - seq[i].altitude) < 1e-9      # altitude from the rangefinder
    pos = np.array([e.position[:2] for e, _ in res])
    truth = np.array([t[:2] for _, t in res])
    err = np.linalg.norm(pos - truth, axis=1)
    assert err.max() < 0.2
    if direction == "take-off":
        assert np.allclose(pos[low], 0.0)                       # the origin, held
    else:
        assert np.allclose(pos[low], pos[high[-1]])             # the last tracked pose, held
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    # no jump where tracking starts (take-off) or stops (landing): the steps next to the hold
    # boundary; elsewhere the climb's frame-to-frame noise (3 px pixel noise, 0.3 deg attitude
    # noise, the truth does not move horizontally) is 0.10-0.16 m at 5-8 m AGL, and which frame
    # peaks moves with LK's 0.02 px stopping tolerance (measured 2026-12-14 with cv2's and our
    # own LK and homography fits)
    b = low[-1] if direction == "take-off" else low[0] - 1     # step b crosses the boundary
    assert step[max(b - 5, 0):b + 6].max() < 0.05
    assert step.max() < 0.2
    # the held pose is less certain than a tracked one
    e_low = res[low[-1]][0]
    assert e_low.covariance[0] > 0.9 * oc.hold_sigma_m ** 2


def _waves(width, height, M=None, n=40, seed=0):
    """(H, W) uint8 image of a sum of plane waves (wavelengths 8-40 px, random directions): a
    texture known in closed form, so that a warped copy is rendered exactly (no resampling);
    M (2, 3): the affine map from this image to the rendered one (None = identity)."""
    rng = np.random.default_rng(seed)
    th, lam = rng.uniform(0, np.pi, n), rng.uniform(8.0, 40.0, n)
    ph, amp = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.0, n)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    if M is not None:
        Mi = np.linalg.inv(np.vstack([M, [0.0, 0.0, 1.0]]))
        xs, ys = Mi[0, 0] * xs + Mi[0, 1] * ys + Mi[0, 2], Mi[1, 0] * xs + Mi[1, 1] * ys + Mi[1, 2]
    f = sum(a * np.sin(2 * np.pi / la * (np.cos(t) * xs + np.sin(t) * ys) + p)
            for t, la, p, a in zip(th, lam, ph, amp))
    return np.clip(np.rint(128 + 90 * f / 12.0), 0, 255).astype(np.uint8)


def _affine(deg, scale, shift, c=(160.0, 120.0)):
    import cv2
    M = cv2.getRotationMatrix2D(c, deg, scale)
    M[:, 2] += shift
    return M


@pytest.mark.parametrize("deg,scale,shift", [(0.0, 1.0, (0.37, -0.61)), (0.0, 1.0, (3.6, -2.3)),
                                             (0.5, 1.005, (2.3, 1.7))])
@pytest.mark.parametrize("window,levels", [(15, 3), (9, 3)])
def test_klt_recovers_known_subpixel_shifts_and_small_affine_warps(deg, scale, shift, window,
                                                                  levels):
    """track_klt on an exactly rendered warp of a closed-form texture: median error < 0.05 px
    from a zero-motion guess (the pyramid takes the up to 4 px), every well-inside point tracked
    and passing the forward-backward check."""
    import cv2

    from companion.core.odometry.tracker import track_klt
    a = _waves(320, 240)
    M = _affine(deg, scale, shift)
    b = _waves(320, 240, M)
    p0 = cv2.goodFeaturesToTrack(a, 150, 0.01, 8).reshape(-1, 2).astype(np.float32)
    p0 = p0[(p0 > 25).all(1) & (p0[:, 0] < 295) & (p0[:, 1] < 215)]
    assert len(p0) > 50
    truth = p0 @ M[:, :2].T.astype(np.float32) + M[:, 2].astype(np.float32)
    q, ok = track_klt(a, b, p0, p0.copy(), window, levels, 0.5)
    assert ok.all()
    err = np.hypot(*(q - truth).T)
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.1


def test_klt_exposure_change_on_band_passed_images_and_points_carried_off_the_image():
    """A gain + offset change is tracked to < 0.1 px on the band-passed images the VO tracks
    (on the grey images the gain biases LK by pixels); a point whose guess is off the image,
    or that the motion carries off it, is reported lost (never garbage); bad and empty input."""
    from companion.core.odometry.klt import highpass
    from companion.core.odometry.tracker import track_klt
    M = _affine(0.3, 1.0, (1.3, -0.8))
    a, b = _waves(320, 240), _waves(320, 240, M)
    p0 = np.array([[x, y] for x in range(30, 300, 24) for y in range(30, 220, 24)], np.float32)
    truth = p0 @ M[:, :2].T.astype(np.float32) + M[:, 2].astype(np.float32)
    b_exp = np.clip(1.2 * b.astype(float) + 10, 0, 255).astype(np.uint8)
    q, ok = track_klt(highpass(a, 9), highpass(b_exp, 9), p0, p0.copy(), 15, 3, 0.5)
    assert ok.all()
    assert np.median(np.hypot(*(q - truth).T)) < 0.1
    out = np.array([[160.0, 120.0], [5.0, 5.0]], np.float32)
    q, ok = track_klt(a, b, out, np.float32([[160.0, 400.0], [-30.0, 5.0]]), 9, 2, 0.5)
    assert not ok.any()
    p = np.array([[30.0, 20.0], [20.0, 25.0]], np.float32)
    with pytest.raises(ValueError, match=r"predicted has shape \(3, 2\).*pts has shape \(2, 2\)"):
        track_klt(a, a, p, np.zeros((3, 2), np.float32), 9, 2)
    q, ok = track_klt(a, a, np.zeros((0, 2)), np.zeros((0, 2)), 9, 2)
    assert q.shape == (0, 2) and ok.shape == (0,)
    q, ok = track_klt(a, a, p, p + 0.2, 9, 2)      # same image: back to the points
    assert ok.all() and np.abs(q - p).max() < 0.05


# ---------------------------------------------------------------- relief: depth ratio, parallax
def _project(f, c, X, C):
    """(N, 2) pixels of world points X (N, 3) seen by a level nadir camera at C (camera axes =
    world axes, z down toward the ground)."""
    d = X - C
    return c + f * d[:, :2] / d[:, 2:3]


def test_depth_ratio_is_exact_over_a_sloped_plane_where_the_area_scale_is_not():
    from companion.core.odometry.metric import depth_ratio
    f, c = 500.0, np.array([319.5, 239.5])
    K = np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])
    Ki = np.linalg.inv(K)
    for slope, t in ((0.1, np.array([15.0, 0.0, 0.0])), (-0.07, np.array([8.0, -9.0, -4.0])),
                     (0.0, np.array([0.0, 0.0, -6.0]))):
        n = np.array([slope, 0.02, 1.0])
        n /= np.linalg.norm(n)
        d = 60.0                                   # plane n.X = d in the keyframe camera
        A = np.eye(3) - np.outer(t, n) / d         # X_frame = X_kf - t (camera moved by t)
        H = K @ A @ Ki * 3.7                       # pixels, any scale
        x_kf = np.array([330.0, 200.0])
        ray = Ki @ np.array([x_kf[0], x_kf[1], 1.0])
        X = ray * d / (n @ ray)                     # the ground point in the keyframe camera
        true_ratio = X[2] / (X[2] - t[2])
        got = depth_ratio(Ki @ H @ K, Ki @ np.array([x_kf[0], x_kf[1], 1.0]), float("nan"))
        assert got == pytest.approx(true_ratio, rel=1e-9)
        Hn = H / H[2, 2]
        w = Hn[2, 0] * x_kf[0] + Hn[2, 1] * x_kf[1] + Hn[2, 2]
        area = math.sqrt(abs(np.linalg.det(Hn)) / abs(w) ** 3)
        if slope != 0.0:                          # the area scale takes the slope for a depth change
            assert abs(area / true_ratio - 1.0) > 0.003
    assert math.isnan(depth_ratio(np.zeros((3, 3)), np.array([0.0, 0.0, 1.0]), float("nan")))


def test_nadir_parallax_finds_the_ground_point_under_the_camera_over_hills():
    from companion.core.odometry.estimators import apply, fit_homography_ls
    from companion.core.odometry.metric import nadir_parallax
    rng = np.random.default_rng(3)
    f, c = 500.0, np.array([319.5, 239.5])
    hill = lambda x, y: 1.5 * np.sin(x / 9.0 + 0.4) * np.cos(y / 13.0) + 0.8 * np.sin(y / 7.0)
    C_kf = np.array([0.0, 0.0, -60.0])
    C = np.array([15.0, 4.0, -60.0])               # 15 m on: the keyframe spacing at 60 m
    xy = rng.uniform([-20.0, -18.0], [30.0, 24.0], (300, 2))
    X = np.c_[xy, -hill(xy[:, 0], xy[:, 1])]        # z down: the ground is at -height
    src = _project(f, c, X, C_kf)
    dst = _project(f, c, X, C) + rng.normal(0, 0.1, (300, 2))   # tracking noise
    H = fit_homography_ls(src, dst)
    Hn = H / H[2, 2]
    G = np.array([[C[0], C[1], -hill(C[0], C[1])]])  # the ground point under the camera
    x_true = _project(f, c, G, C_kf)[0]
    c_nad = _project(f, c, G, C)[0]
    x_plane = apply(np.linalg.inv(Hn), c_nad[None])[0]
    x_corr = x_plane + nadir_parallax(Hn, src, dst, c_nad, 40.0, 8)
    e_plane = np.linalg.norm(x_plane - x_true)
    e_corr = np.linalg.norm(x_corr - x_true)
    assert e_plane > 1.5                            # the plane misplaces it by 2.5 px (0.3 m)
    assert e_corr < 0.4 * e_plane                  # (seeds 1-5: 0.25-0.38)
    # too few points near the nadir: no correction
    far = np.linalg.norm(dst - c_nad, axis=1) > 200
    assert np.all(nadir_parallax(Hn, src[far], dst[far], c_nad, 40.0, 8) == 0.0)


def test_nadir_parallax_kernel_equals_the_numpy_sums(monkeypatch):
    """The numba kernel of nadir_parallax against the numpy expression it replaced (sums in
    another order: equal to ~1e-12 px), also with too few points near the nadir."""
    from companion.core.odometry import metric
    rng = np.random.default_rng(5)
    src = rng.uniform(0, 640, (250, 2))
    Hn = np.array([[1.02, 0.01, 3.0], [-0.012, 0.99, -2.0], [2e-5, -1e-5, 1.0]])
    dst = metric.apply(Hn, src) + rng.normal(0, 0.5, (250, 2))
    c_nad = np.array([330.0, 250.0])
    for radius, mn in ((40.0, 8), (80.0, 8), (5.0, 8)):
        got = metric.nadir_parallax(Hn, src, dst, c_nad, radius, mn)
        monkeypatch.setattr(metric, "_parallax_nb", None)
        ref = metric.nadir_parallax(Hn, src, dst, c_nad, radius, mn)
        monkeypatch.undo()
        assert np.allclose(got, ref, rtol=0, atol=1e-12), (radius, got, ref)
    assert np.all(metric.nadir_parallax(Hn, src, dst, c_nad, 5.0, 8) == 0.0)   # too few near


def test_coarse_pass_subset_stays_inside_the_view(world, monkeypatch):
    """The KLT coarse pass tracks its 32-point subset among the keyframe points predicted inside
    the current view, so late in a keyframe (the overlap shrinking) it does not lose the subset
    and fall back to tracking every point at full resolution (a fixed subset does)."""
    import companion.core.odometry.klt as klt_mod
    cam = Camera(640, 480, 500.0, 500.0, 320.0, 240.0)
    seq = make_flight("line", 120, cam, world, seed=3, speed=6.0, altitude=25.0, att_noise_deg=0.25,
                      alt_noise=0.05, pixel_noise=2.0, yaw_rate_dps=5.0)
    calls = []
    orig = klt_mod.track_klt

    def spy(kf_image, image, pts, *a, **kw):
        calls.append(len(pts))
        return orig(kf_image, image, pts, *a, **kw)

    monkeypatch.setattr(klt_mod, "track_klt", spy)
    res = run(VisualOdometry(cfg(), cam), seq)
    assert all(e.status.has_position for e, _ in res)
    # per tracked frame: the 32-point coarse pass and the 300-point fine pass, nothing more
    assert calls.count(32) >= 100 and len(calls) == 2 * calls.count(32), calls[:12]
    e, truth = res[-1]
    assert float(np.linalg.norm(e.position[:2] - truth[:2])) < 0.005 * path_length(seq)


def test_surf_keypoints_snap_to_pixels_lk_can_track():
    """A SURF keypoint sits at a blob centre, where the gradient vanishes; snap_to_corners moves
    it within its radius to the pixel whose structure tensor is best conditioned (the smaller
    eigenvalue is largest there), never further than the radius."""
    import cv2

    from companion.core.odometry.klt import min_eigenvalue, snap_to_corners
    img = np.full((120, 160), 60, np.uint8)
    centres = np.array([[30.0, 40.0], [90.0, 70.0], [130.0, 30.0]])
    for x, y in centres:
        cv2.circle(img, (int(x), int(y)), 10, 200, -1)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    # the structure tensor's smaller eigenvalue, from the gradients' moments over 9 x 9 px
    gx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=3)
    a, b, c = (cv2.boxFilter(m, -1, (9, 9), normalize=False) for m in (gx * gx, gx * gy, gy * gy))
    eig = 0.5 * (a + c) - np.sqrt((0.5 * (a - c)) ** 2 + b * b)
    ev = min_eigenvalue(img, 9)
    assert np.allclose(ev / ev.max(), eig / eig.max(), atol=1e-4)     # = it, up to a factor
    eig = ev
    radius = np.array([12, 12, 14])
    p, v = snap_to_corners(eig, centres, radius)
    for i, (x, y) in enumerate(centres):
        assert eig[int(y), int(x)] < 0.05 * v[i]                  # the centre: ill-conditioned
        assert np.all(np.abs(p[i] - centres[i]) <= radius[i])
        r = radius[i]
        assert v[i] == pytest.approx(eig[int(y) - r:int(y) + r + 1, int(x) - r:int(x) + r + 1].max())


def test_default_tracks_adaptive_surf_keyframes_and_reports_the_threshold(world):
    """The default VO detects adaptive SURF on its keyframes (N in the [adaptive] band, the
    eq. 2 threshold reported on every frame) and tracks those keypoints with KLT."""
    c = cfg()
    assert c.odometry.tracker == "klt" and c.odometry.klt.points == "surf"
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 90, cam, world, seed=1, speed=6.0, altitude=22.0, tilt_deg=6.0,
                      yaw_rate_dps=8.0)
    res = run(VisualOdometry(c, cam), seq)
    assert all(e.status.has_position for e, _ in res)
    kfs = [e for e, _ in res if e.keyframe]
    assert len(kfs) >= 2
    ad = c.adaptive
    assert all(ad.range_min <= e.features <= ad.range_max for e in kfs), [e.features for e in kfs]
    assert all(e.threshold > 0 for e, _ in res)
    from companion.tools.replay import threshold_kind
    assert threshold_kind(VisualOdometry(c, cam)) == "Hessian threshold"
    e, truth = res[-1]
    assert float(np.linalg.norm(e.position[:2] - truth[:2])) < 0.004 * path_length(seq)


@pytest.mark.parametrize("heading", ["telemetry", "own"])
def test_a_due_keyframe_built_by_finish_gives_the_same_estimates(world, heading):
    """A keyframe that is due is built after the frame's estimate: by finish() (the service,
    once the estimate is sent) or else first thing in the next process(). Both give the same
    estimates, bit for bit; with finish() the frame that made it due spends no detection time
    (its timings have no "detect"), and the build's stage times go to the next estimate."""
    c = cfg(heading=heading)
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 60, cam, world, seed=1, speed=8.0, altitude=20.0, tilt_deg=6.0,
                      yaw_rate_dps=12.0)
    a, b = VisualOdometry(c, cam), VisualOdometry(c, cam)
    assert not a.finish()                                   # nothing due yet
    due = 0
    for s in seq:
        ea = a.process(s.frame, s.t, s.attitude, s.altitude)
        eb = b.process(s.frame, s.t, s.attitude, s.altitude)
        if eb.keyframe and eb.status is Status.OK:
            due += 1
            assert b.pending and "detect" not in eb.timings
            assert b.finish() and not b.pending
            assert not b.finish()
        for x, y in ((ea.position, eb.position), (ea.covariance, eb.covariance)):
            np.testing.assert_array_equal(x, y)
        assert (ea.yaw, ea.status, ea.keyframe, ea.features, ea.inliers, ea.message) == \
               (eb.yaw, eb.status, eb.keyframe, eb.features, eb.inliers, eb.message)
    assert due >= 2
    # the build's time reaches the next estimate
    b2 = VisualOdometry(c, cam)
    got = False
    for s in seq:
        e = b2.process(s.frame, s.t, s.attitude, s.altitude)
        if got:
            assert "detect" in e.timings and "keyframe" in e.timings
            break
        if e.keyframe and e.status is Status.OK:
            b2.finish()
            got = True
    assert got


def test_a_due_keyframe_with_too_few_points_keeps_the_old_one_and_says_so(world):
    """The build after the estimate finds too few points (a view gone blank in the frame
    chosen as the keyframe: here the view is blanked between the estimate and the build): the
    old keyframe stays, tracking goes on, and the next estimate says why."""
    c = cfg()
    cam = Camera.from_config(c.camera)
    seq = make_flight("line", 60, cam, world, seed=1, speed=8.0, altitude=20.0)
    vo = VisualOdometry(c, cam)
    old = None
    for i, s in enumerate(seq):
        e = vo.process(s.frame, s.t, s.attitude, s.altitude)
        if old is not None:
            assert vo._kf is old                              # the old keyframe kept
            assert e.status is Status.OK and "the old keyframe kept" in e.message, e.message
            break
        if e.keyframe and e.status is Status.OK and i > 3:
            vo._pending.rf.image[:] = 128                    # the chosen view, blank
            if vo._pending.frame is not None:                # (drawn again in the build)
                vo._pending.frame[:] = 128
            old = vo._kf
            assert vo.finish()
    assert old is not None


def test_keyframe_detects_again_when_its_adaptive_detection_ends_below_the_band(world):
    """A keyframe's adaptive SURF detection whose in-frame passes run out below the band (its
    threshold set for another view: the first keyframe after a take-off) detects again from the
    lowered threshold, until N is in the band (or the floor, or a few tries); one pass alone
    would have left the keyframe with too few points to track."""
    from companion.core.odometry.features import make_detector
    from companion.core.odometry.keyframe import make_keyframe
    from companion.core.odometry.klt import KltTracker
    c = Config().replace(adaptive={"initial": 3000.0, "max_iterations": 3})
    cam = Camera.from_config(c.camera)
    frame = make_flight("hover", 1, cam, world, seed=2, altitude=22.0)[0].frame
    mask = np.full(frame.shape, 255, np.uint8)
    one = make_detector(c).detect_and_describe(frame, mask, describe=False)
    assert one.n < c.adaptive.range_min                  # one detection: below the band
    det = make_detector(c)
    klt = KltTracker(c.odometry.klt, c.odometry.estimator, c.odometry.inlier_px)
    kf, feats = make_keyframe(0, frame, mask, 0.0, (0, 0), 22.0, np.zeros(2), 1e-6, 0.0,
                              c.odometry, det, klt)
    assert kf is not None and feats.n > one.n and feats.threshold < one.threshold
    assert feats.n >= c.adaptive.range_min or feats.threshold <= c.adaptive.h_min
    orb = make_detector(Config().replace(odometry={"detector": "orb"}))
    assert not orb.short(orb.detect_and_describe(frame, mask, describe=False))



def test_view_ncc_is_the_ncc_over_the_common_view(world):
    """photometric.view_ncc (cv2 masked means; the keyframe's reduced view passed in once per
    keyframe) is the plain NCC over the 1/4 views' common pixels, eroded by one pixel."""
    import cv2

    from companion.core.odometry.photometric import reduce, view_ncc
    cam = Camera.from_config(Config().camera)
    kf = make_flight("hover", 1, cam, world, seed=5, altitude=22.0)[0].frame.copy()
    kf[:, :70] = 0                                               # outside the view
    rng = np.random.default_rng(2)
    for noise in (False, True):
        H = np.array([[1.02, 0.03, 12.0], [-0.02, 0.99, -7.0], [2e-5, -1e-5, 1.0]])
        cur = (rng.integers(0, 256, kf.shape, dtype=np.uint8) if noise
               else cv2.warpPerspective(kf, H, (kf.shape[1], kf.shape[0])))
        a = cv2.resize(kf, (kf.shape[1] // 4, kf.shape[0] // 4), interpolation=cv2.INTER_AREA)
        b = cv2.resize(cur, (cur.shape[1] // 4, cur.shape[0] // 4), interpolation=cv2.INTER_AREA)
        S = np.diag([4.0, 4.0, 1.0])
        bw = cv2.warpPerspective(b, np.linalg.inv(S) @ H @ S, (a.shape[1], a.shape[0]),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        valid = cv2.erode(((a > 0) & (bw > 0)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        x, y = a[valid] - a[valid].mean(), bw[valid] - bw[valid].mean()
        want = float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))
        got = view_ncc(kf, cur, H, kf_small=reduce(kf))
        assert got == pytest.approx(want, abs=1e-5) and got == pytest.approx(view_ncc(kf, cur, H))
        assert (got < 0.2) if noise else (got > 0.9)
        # the numba sums give the cv2 path's value
        import companion.core.odometry.photometric as ph
        if ph._ncc_sums is not None:
            k, ph._ncc_sums = ph._ncc_sums, None
            try:
                assert view_ncc(kf, cur, H, kf_small=reduce(kf)) == got
            finally:
                ph._ncc_sums = k


def test_view_ncc_on_the_pyramid_reduced_views_still_separates(world):
    """The KLT path reduces both views by two cv2.pyrDown (photometric.pyramid_reduce, the first
    the coarse pass's): a true fit still correlates far above min_view_ncc, a frame of noise, a
    flat frame and an unrelated place of the same ground texture far below (or NaN)."""
    import cv2

    from companion.core.odometry.photometric import pyramid_reduce, reduce, view_ncc
    cam = Camera.from_config(Config().camera)
    kf = make_flight("hover", 1, cam, world, seed=5, altitude=22.0)[0].frame.copy()
    kf[:, :70] = 0
    other = make_flight("line", 60, cam, world, seed=6, speed=8.0, altitude=22.0)[-1].frame
    rng = np.random.default_rng(3)
    H = np.array([[1.02, 0.03, 12.0], [-0.02, 0.99, -7.0], [2e-5, -1e-5, 1.0]])
    true = cv2.warpPerspective(kf, H, (kf.shape[1], kf.shape[0]))
    noisy = np.clip(true + rng.normal(0, 6, true.shape), 0, 255).astype(np.uint8)
    noise = rng.integers(0, 256, kf.shape, dtype=np.uint8)
    ks = pyramid_reduce(kf, cv2.pyrDown(kf))
    assert ks.shape == reduce(kf).shape and np.array_equal(ks, pyramid_reduce(kf))
    lim = Config().odometry.min_view_ncc
    for img, good in ((true, True), (noisy, True), (noise, False), (other, False)):
        got = view_ncc(kf, img, H, kf_small=ks, small=pyramid_reduce(img))
        ref = view_ncc(kf, img, H, kf_small=reduce(kf))
        assert abs(got - ref) < 0.1, (got, ref)
        assert (got > 0.9) if good else (got < 0.3), got
        assert (got > lim) == good
    flat = np.full(kf.shape, 90, np.uint8)
    got = view_ncc(kf, flat, H, kf_small=ks, small=pyramid_reduce(flat))
    assert not got >= lim                           # NaN (flat): not judged, never passes


def test_view_ncc_on_pyramid_views_leaves_their_darkened_rims_out():
    """Two cv2.pyrDown blur the black outside a view ~1.5 reduced px into it: those darkened
    rims correlate between any two views with the same border. Two unrelated frames of noise
    with one black border correlated 0.3-0.4 in the VO (a keyframe made of noise, then a frame
    of noise); with border_px = 2 (what the VO passes for these views) the rims are left out:
    noise on noise ~0, and a true fit's NCC comes back to the INTER_AREA one's."""
    import cv2

    from companion.core.odometry.photometric import pyramid_reduce, reduce, view_ncc
    rng = np.random.default_rng(11)
    a = rng.integers(1, 256, (480, 640), dtype=np.uint8)
    b = rng.integers(1, 256, (480, 640), dtype=np.uint8)
    for img in (a, b):                              # one invalid border, as a rectified view has
        img[:, :90] = 0
        img[:40, :] = 0
    H = np.eye(3)
    raw = view_ncc(a, b, H, kf_small=pyramid_reduce(a), small=pyramid_reduce(b))
    trimmed = view_ncc(a, b, H, kf_small=pyramid_reduce(a), small=pyramid_reduce(b), border_px=2)
    assert raw > 0.05 and abs(trimmed) < 0.03, (raw, trimmed)
    # a smooth textured view shifted by a few pixels: trimmed pyramid NCC ~ the INTER_AREA one
    tex = cv2.GaussianBlur(rng.integers(0, 256, (480, 640), dtype=np.uint8), (0, 0), 3)
    tex = np.clip(tex.astype(np.int16) * 4 - 380, 1, 255).astype(np.uint8)
    tex[:, :90] = 0
    Hs = np.array([[1.0, 0.0, 6.0], [0.0, 1.0, -4.0], [0.0, 0.0, 1.0]])
    cur = cv2.warpPerspective(tex, Hs, (640, 480))
    ref = view_ncc(tex, cur, Hs, kf_small=reduce(tex))
    got = view_ncc(tex, cur, Hs, kf_small=pyramid_reduce(tex), small=pyramid_reduce(cur),
                   border_px=2)
    assert got > 0.9 and abs(got - ref) < 0.05, (got, ref)


def test_snap_kernel_picks_the_reference_loops_pixel():
    """The row-wise snapping kernel (a vectorised maximum per row) returns what the reference
    loop (one comparison per pixel, the first maximum in row-major order) returns: on the
    min-eigenvalue map of a textured view and on maps full of ties, with squares reaching
    over the borders and overlapping."""
    from companion.core.odometry import klt as klt_mod
    from companion.core.odometry.synthetic import procedural_texture
    rng = np.random.default_rng(7)
    tex = procedural_texture(512, seed=2)
    maps = [klt_mod.min_eigenvalue(np.ascontiguousarray(tex[:240, :320]), 9)]
    for _ in range(20):
        levels = int(rng.integers(1, 6))            # few distinct values: many ties
        maps.append(rng.integers(0, levels, (int(rng.integers(5, 60)),
                                             int(rng.integers(5, 60)))).astype(np.float32))
    maps.append(np.full((17, 23), -0.0, np.float32))
    for eig in maps:
        h, w = eig.shape
        n = 200
        xi = rng.integers(-4, w + 4, n).astype(np.int64)
        yi = rng.integers(-4, h + 4, n).astype(np.int64)
        r = rng.integers(0, 20, n).astype(np.int64)
        ref_p, ref_v = np.empty((n, 2), np.float32), np.empty(n, np.float32)
        klt_mod._snap_py(eig, xi, yi, r, ref_p, ref_v)
        p, v = klt_mod.snap_to_corners(eig, np.stack([xi, yi], 1).astype(np.float64), r)
        assert np.array_equal(p, ref_p)
        assert np.array_equal(v, ref_v)


def test_spread_ranks_within_cells_as_the_loop_did():
    """spread's rank within each grid cell (vectorised) gives the order the per-cell loop gave:
    rank 0 of every cell first (cell order), then rank 1, ..."""
    from companion.core.odometry.klt import spread
    rng = np.random.default_rng(3)
    mask = np.full((240, 320), 255, np.uint8)
    mask[:, :20] = 0
    for _ in range(10):
        n = int(rng.integers(50, 600))
        pts = rng.uniform([0, 0], [320, 240], (n, 2)).astype(np.float32)
        resp = rng.integers(0, 5, n).astype(np.float32)        # ties in the response
        kmax = int(rng.integers(20, 200))
        got = spread(pts, resp, mask, kmax)
        # the loop it replaces
        import math
        xi, yi = np.clip(pts[:, 0].astype(int), 0, 319), np.clip(pts[:, 1].astype(int), 0, 239)
        idx = np.nonzero(mask[yi, xi] > 0)[0]
        if len(idx) <= kmax:
            assert np.array_equal(got, idx)
            continue
        g = max(2, int(round(math.sqrt(kmax / 4))))
        cell = (np.minimum(pts[idx, 1] * g / 240, g - 1).astype(int) * g
                + np.minimum(pts[idx, 0] * g / 320, g - 1).astype(int))
        order = np.lexsort((-resp[idx], cell))
        idx, cell = idx[order], cell[order]
        rank = np.zeros(len(idx), int)
        start = np.r_[0, np.nonzero(np.diff(cell))[0] + 1]
        for s, e in zip(start, np.r_[start[1:], len(idx)]):
            rank[s:e] = np.arange(e - s)
        assert np.array_equal(got, idx[np.argsort(rank, kind="stable")[:kmax]])
