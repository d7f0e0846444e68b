"""The wandering error of a node's fixes (a GPS bias): one state per `fix.bias_step_s`,
linked by a Gauss-Markov step or a random walk."""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgloc.core.config import FixConfig
from fgloc.core.keys import KeyAllocator
from fgloc.core.timebase import elapsed_reaches
from fgloc.estimator.delta import GraphDelta


@dataclass
class BiasChain:
    """The wandering error of one node's fixes: one state per step, linked by a
    random walk or a Gauss-Markov step (`FixBiases._step`)."""

    node_id: str
    steps: list[tuple[float, int]] = field(default_factory=list)  # (start time, key)


class FixBiases:
    """Every node's bias chain, its states and factors added to the builder's delta."""

    def __init__(self, config: FixConfig, keys: KeyAllocator) -> None:
        self.config, self.keys = config, keys
        self.chains: dict[str, BiasChain] = {}
        # each node's walk (m/√s) where one was fitted to its fixes (fgloc.estimator.biaswalk)
        self.walk_m_sqrt_s: dict[str, float] = {}

    def key(self, node_id: str, t: float, sigma: np.ndarray, delta: GraphDelta) -> int:
        """The key of the node's fix bias at `t` (a new state each `fix.bias_step_s`)."""
        chain = self.chains.setdefault(node_id, BiasChain(node_id))
        if chain.steps and not elapsed_reaches(chain.steps[-1][0], t, self.config.bias_step_s):
            return chain.steps[-1][1]
        key = self.keys.bias(node_id)
        zero = np.zeros(3)
        if chain.steps:
            t_prev, key_prev = chain.steps[-1]
            walk = self.walk_m_sqrt_s.get(node_id, self.config.bias_walk_m_sqrt_s)
            delta.factors.add(self._step(key_prev, key, max(t - t_prev, 1e-3), sigma, walk))
        else:
            noise = gtsam.noiseModel.Diagonal.Sigmas(sigma)
            delta.factors.add(gtsam.PriorFactorPoint3(key, zero, noise))
        chain.steps.append((t, key))
        delta.values.insert(key, zero)
        delta.stamps[key] = t
        return key

    def _step(
        self, key_prev: int, key: int, dt_s: float, sigma: np.ndarray, walk_m_sqrt_s: float
    ) -> gtsam.NonlinearFactor:
        """How a fix bias moves over `dt_s`: a first-order Gauss-Markov process of the fix's
        own sigma and correlation time `fix.bias_tau_s` (b' = phi b + w, phi = exp(-dt/tau),
        w of variance sigma^2 (1 - phi^2): it wanders, but stays near its sigma), a linear
        factor; with tau 0, a random walk of `walk_m_sqrt_s`."""
        cfg = self.config
        if cfg.bias_tau_s <= 0.0:
            step = walk_m_sqrt_s * np.sqrt(dt_s)
            noise = gtsam.noiseModel.Isotropic.Sigma(3, step)
            return gtsam.BetweenFactorPoint3(key_prev, key, np.zeros(3), noise)
        phi = float(np.exp(-dt_s / cfg.bias_tau_s))
        walk = gtsam.noiseModel.Diagonal.Sigmas(sigma * np.sqrt(1.0 - phi**2))
        linear = gtsam.JacobianFactor(key_prev, phi * np.eye(3), key, -np.eye(3), np.zeros(3), walk)
        at_zero = gtsam.Values()
        at_zero.insert(key_prev, np.zeros(3))
        at_zero.insert(key, np.zeros(3))
        return gtsam.LinearContainerFactor(linear, at_zero)
