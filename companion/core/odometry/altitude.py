"""Height above the ground at each frame: the rangefinder reading gated against and fused with
the altitude the images predict (a 1-D Kalman filter). Pure."""
from __future__ import annotations

import math

__all__ = ["AltitudeFilter"]


class AltitudeFilter:
    """1-D Kalman filter of the height above the ground ``h`` (m).

    Prediction (:meth:`update`'s ``pred``): the last frame's height through the image's depth
    ratio, with process noise ``relief`` x the horizontal step (the relief the plane model
    does not predict) and ``scale_noise`` x h (the fit's depth ratio). Measurement: the
    rangefinder, sigma ``noise_m`` + ``noise_frac`` x h. A reading off by more than
    ``gate_sigma`` innovation sigmas or ``gate`` (fraction) is a glitch (also a partial
    one: a glitch sample interpolated with a good one at the frame time) and replaced by the
    prediction; after ``max_rejects`` rejections in a row the filter restarts on the reading
    (a real step of the ground). ``ac``: the [odometry.altitude] config.

    ``drift`` (m): the cross-check against the image scale -- the innovations (reading - the
    image's prediction) of the accepted readings, summed with a forgetting time of
    ``drift_tau_s``. Noise averages out; a rangefinder that is stuck while the images zoom, or
    biased slowly away from what the images say, adds up: ``drift**2`` goes into the height's
    sent variance (issue 13: a stuck or drifting reading was sent with a 0.25 m sigma)."""

    def __init__(self, ac):
        self.ac = ac
        self.h = float("nan")         # filtered height (m); NaN before the first keyframe
        self.var = float("nan")       # its variance (m^2)
        self.rejects = 0              # readings rejected in a row
        self.drift = 0.0              # image-scale cross-check (m), see the class docstring

    def range_var(self, r: float) -> float:
        """Variance (m^2) of a rangefinder reading of ``r`` m."""
        return (self.ac.noise_m + self.ac.noise_frac * r) ** 2

    def restart(self, reading: float) -> None:
        """Take the reading as is (first keyframe, held pose)."""
        self.h = reading
        self.var = self.range_var(reading)

    def update(self, reading: float, pred: float, dxy: float, dt: float = 0.0) -> tuple[float, bool]:
        """The height at this frame and whether the reading was rejected. ``pred``: the
        image-predicted height (m); ``dxy``: the horizontal step since the last frame (m);
        ``dt``: the time since it (s, for ``drift``)."""
        ac = self.ac
        var_r = self.range_var(reading)
        var_p = self.var + (ac.relief * dxy) ** 2 + (ac.scale_noise * pred) ** 2
        if not math.isfinite(var_p):
            var_p = var_r
        nu = reading - pred
        S = var_p + var_r
        bad = (abs(nu) > ac.gate * pred
               or (ac.gate_sigma > 0 and nu * nu > ac.gate_sigma ** 2 * S))
        if bad and self.rejects < ac.max_rejects:
            self.rejects += 1
            self.h, self.var = pred, var_p
            return pred, True
        self.rejects = 0
        if bad:                       # a real step: restart on the reading
            self.h, self.var = reading, var_r
            return reading, False
        tau = ac.drift_tau_s
        if tau > 0 and math.isfinite(nu):
            self.drift = self.drift * math.exp(-max(dt, 0.0) / tau) + nu
        k = var_p / S
        self.h, self.var = pred + k * nu, (1.0 - k) * var_p
        return self.h, False
