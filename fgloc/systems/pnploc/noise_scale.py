"""How much noisier a tag's TDoAs are than their declared sigma, estimated from its own
innovations (fgloc issue 24): a declared sigma is a device's guess, and NLOS, multipath or a
wrong guess make the actual errors several times larger. A gate at p = 1e-6 on the declared
sigma then throws most TDoAs away, the tag stops fitting and re-enters, over and over.

What is estimated is the scale of the errors' core, not of all of them: NLOS drawn per
arrival is a mixture (most arrivals clean, some late), and a scale that took in the late ones
would make the clean ones look no better than them. Each batch of innovations `r` (measured
minus predicted) with their predicted variances `s = H P H' + lambda * var` gives
`lambda * (q25(|r| / sqrt(s)) / Q25_NORMAL)^2`, the lower quartile of the normalised
innovations against that of a standard normal's absolute value; the scale `lambda`
follows it in the log domain with time constant `tau_s`, and is never below 1 (the declared
sigma is a floor, not a guess to shrink) nor above `MAX_SCALE`.
"""

from __future__ import annotations

import math

import numpy as np

Q25_NORMAL = 0.3186394  # the lower quartile of |N(0, 1)|
MAX_SCALE = 100.0  # a variance at most this many times the declared (sigma x 10)
ENTRY_MAX_SCALE = 25.0  # an entry fit explains its TDoAs at sigma x 5 at most
MIN_BATCH = 4  # fewer innovations than this say too little to move the scale


class NoiseScale:
    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.scale = 1.0  # variance factor lambda, between 1 and MAX_SCALE
        self._log = 0.0  # its estimate's log, unclipped (clipping each step would bias it up)
        self.t: float | None = None

    def observe(self, t: float, innovation: np.ndarray, s: np.ndarray) -> float:
        """Take a batch's innovations and their variances (computed with the current
        scale); the scale after it."""
        if len(innovation) < MIN_BATCH:
            return self.scale
        q25 = float(np.percentile(np.abs(innovation) / np.sqrt(s), 25))
        target = math.log(self.scale) + 2.0 * math.log(max(q25, 1e-9) / Q25_NORMAL)
        dt = self.tau_s if self.t is None else max(t - self.t, 0.0)
        self.t = t if self.t is None else max(self.t, t)
        gain = 1.0 - math.exp(-dt / self.tau_s)
        self._log = (1.0 - gain) * self._log + gain * min(target, math.log(MAX_SCALE))
        self.scale = min(max(math.exp(self._log), 1.0), MAX_SCALE)
        return self.scale

    def at_least(self, scale: float) -> None:
        """Start from `scale` if it is larger (an entry fit's estimate)."""
        if scale > self.scale:
            self.scale = min(scale, MAX_SCALE)
            self._log = math.log(self.scale)
