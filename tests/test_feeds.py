"""The service's attitude feed: a jump faster than [attitude] max_rate_dps is a glitch (issue 13:
a 20 deg jump for 1 s was rectified with and sent positions outside 3 sigma)."""
import math

from pymavlink.dialects.v20 import ardupilotmega as M

from companion.config import Config
from companion.service.feeds import AttitudeFeed


def _feed(samples, cfg=None):
    f = AttitudeFeed(cfg or Config())
    for t, roll in samples:
        f.on_message("ATTITUDE", M.MAVLink_attitude_message(int(t * 1000), roll, 0.0, 0.0, 0, 0, 0),
                     t, lambda: None)
    return f


def test_a_short_jump_is_dropped_and_the_values_after_it_are_taken():
    j = math.radians(20.0)
    # 50 Hz; 20 deg off from 1.00 s to 1.50 s (25 samples), then back
    samples = [(k * 0.02, (j if 50 <= k < 75 else 0.0) + 0.01 * math.sin(k * 0.1)) for k in range(120)]
    f = _feed(samples)
    assert f.stats["att_steps"] == 25
    a = f.buffer.at(1.2)                     # inside the glitch: interpolated between good ones
    assert abs(a.roll) < math.radians(1.0)
    assert abs(f.buffer.at(2.0).roll - samples[100][1]) < 1e-6


def test_a_step_that_lasts_is_real_and_taken_after_step_confirm_s():
    j = math.radians(20.0)
    samples = [(k * 0.02, j if k >= 50 else 0.0) for k in range(250)]
    f = _feed(samples)
    confirm = Config().attitude.step_confirm_s
    assert f.stats["att_steps"] == round(confirm / 0.02)
    assert abs(f.buffer.at(4.9).roll - j) < 1e-6


def test_fast_but_continuous_motion_is_not_a_glitch():
    # 300 deg/s roll rate, sampled at 50 Hz (6 deg per sample): below 500 deg/s
    samples = [(k * 0.02, math.radians(300.0) * k * 0.02 % (2 * math.pi) - math.pi) for k in range(100)]
    f = _feed(samples)
    assert f.stats["att_steps"] == 0
