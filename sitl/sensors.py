"""Simulated GNSS receiver and barometer: measurements distinct from truth.

GNSS: white noise + a bias that random-walks (first-order Gauss-Markov so it stays
bounded), dropouts (no fix), scheduled on/off and position jumps. Barometer: slow drift.
Pure numpy; deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class GnssFix:
    """One GNSS measurement in local NED relative to home [m]; `valid` False = no fix."""

    t_s: float
    valid: bool
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    eph_m: float
    epv_m: float
    satellites: int


class GnssModel:
    """GNSS receiver error model.

    Parameters
    ----------
    noise_m : white position noise per horizontal axis [m] (vertical x1.5)
    bias_sigma_m : steady-state standard deviation of the bias random walk [m]
    bias_tau_s : correlation time of the bias [s]
    vel_noise_m_s : velocity noise [m/s]
    dropout_per_s : rate of spontaneous dropouts [1/s]; each lasts ~0.5-2 s
    seed : random seed
    """

    def __init__(self, noise_m: float = 0.3, bias_sigma_m: float = 0.8, bias_tau_s: float = 300.0,
                 vel_noise_m_s: float = 0.05, dropout_per_s: float = 0.0, seed: int = 1) -> None:
        if noise_m < 0 or bias_sigma_m < 0 or bias_tau_s <= 0 or dropout_per_s < 0:
            raise ValueError("GnssModel: noise_m, bias_sigma_m, dropout_per_s >= 0 and bias_tau_s > 0")
        self.noise_m, self.bias_sigma_m, self.bias_tau_s = noise_m, bias_sigma_m, bias_tau_s
        self.vel_noise_m_s, self.dropout_per_s = vel_noise_m_s, dropout_per_s
        self._rng = np.random.default_rng(seed)
        self.bias_m = self._rng.standard_normal(3) * bias_sigma_m * np.array([1.0, 1.0, 1.5])
        self.jump_m = np.zeros(3)
        self.off_until_s = -1.0
        self._dropout_until_s = -1.0

    def set_off(self, t_s: float, duration_s: float) -> None:
        self.off_until_s = t_s + duration_s

    def set_on(self) -> None:
        self.off_until_s = -1.0

    def add_jump(self, metres: float) -> None:
        h = float(self._rng.uniform(0, 2 * math.pi))
        self.jump_m = self.jump_m + metres * np.array([math.cos(h), math.sin(h), 0.0])

    def available(self, t_s: float) -> bool:
        return t_s >= self.off_until_s and t_s >= self._dropout_until_s

    def error_m(self) -> np.ndarray:
        """Current slowly varying error (bias + jumps) without the white noise [m]."""
        return self.bias_m + self.jump_m

    def step(self, t_s: float, dt_s: float) -> None:
        """Advance the bias random walk and the dropout process by dt_s."""
        a = math.exp(-dt_s / self.bias_tau_s)
        self.bias_m = a * self.bias_m + math.sqrt(1 - a * a) * self.bias_sigma_m * \
            self._rng.standard_normal(3) * np.array([1.0, 1.0, 1.5])
        if self.dropout_per_s > 0 and self._rng.random() < self.dropout_per_s * dt_s:
            self._dropout_until_s = t_s + float(self._rng.uniform(0.5, 2.0))

    def measure(self, t_s: float, true_pos_m: np.ndarray, true_vel_m_s: np.ndarray) -> GnssFix:
        """A fix of the true NED position/velocity (or an invalid fix when off)."""
        if not self.available(t_s):
            return GnssFix(t_s, False, np.full(3, np.nan), np.full(3, np.nan), 99.99, 99.99, 0)
        noise = self._rng.standard_normal(3) * self.noise_m * np.array([1.0, 1.0, 1.5])
        vnoise = self._rng.standard_normal(3) * self.vel_noise_m_s
        return GnssFix(t_s, True, true_pos_m + self.error_m() + noise, true_vel_m_s + vnoise,
                       max(self.noise_m * 2.0, 0.5), max(self.noise_m * 3.0, 0.8), 12)


class BaroModel:
    """Barometric altitude with a slow drift (random walk) and noise [m]."""

    def __init__(self, drift_m_per_sqrt_s: float = 0.02, noise_m: float = 0.05, seed: int = 2) -> None:
        self._rng = np.random.default_rng(seed)
        self.drift_m_per_sqrt_s, self.noise_m = drift_m_per_sqrt_s, noise_m
        self.offset_m = 0.0

    def step(self, dt_s: float) -> None:
        self.offset_m += self.drift_m_per_sqrt_s * math.sqrt(dt_s) * float(self._rng.standard_normal())

    def measure(self, true_up_m: float) -> float:
        return true_up_m + self.offset_m + self.noise_m * float(self._rng.standard_normal())
