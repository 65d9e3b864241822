"""Cable kinematics: inverse (pose → lengths), forward (measured lengths → pose) and the encoder map.

With n ≥ 4 cables for 3 unknowns the forward problem is over-determined, so the least-squares residual
carries information: a slack or slipped cable, or a bad encoder, shows up as a length residual far above
the encoder quantisation instead of being silently averaged into the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdpr_hil.config import RigConfig
from cdpr_hil.model import cable_vectors, unit_vectors


def cable_lengths(winches_m: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """Straight-line cable lengths from each winch to the payload, m."""
    return np.linalg.norm(cable_vectors(winches_m, position_m), axis=1)


def length_jacobian(winches_m: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """∂L/∂x_p, (n, 3): a cable gets longer as the payload moves away from its winch."""
    return -unit_vectors(winches_m, position_m)


def cable_rates(winches_m: np.ndarray, position_m: np.ndarray, velocity_mps: np.ndarray) -> np.ndarray:
    """Cable length rates L̇ = (∂L/∂x) ẋ, m/s."""
    return length_jacobian(winches_m, position_m) @ np.asarray(velocity_mps, dtype=float)


def velocity_from_rates(winches_m: np.ndarray, position_m: np.ndarray, rates_mps: np.ndarray) -> np.ndarray:
    """Least-squares payload velocity from measured cable rates (pseudo-inverse of ∂L/∂x)."""
    return np.linalg.pinv(length_jacobian(winches_m, position_m)) @ np.asarray(rates_mps, dtype=float)


@dataclass(frozen=True)
class FkResult:
    position_m: np.ndarray
    residual_m: np.ndarray  # measured − model length per cable at the solution
    rms_residual_m: float
    iterations: int
    converged: bool  # the iteration met its step tolerance
    consistent: bool  # converged and the residual is within the stated bound

    @property
    def ok(self) -> bool:
        return self.converged and self.consistent


def forward_kinematics(
    winches_m: np.ndarray,
    lengths_m: np.ndarray,
    initial_m: np.ndarray,
    residual_bound_m: float,
    step_tol_m: float = 1e-10,
    max_iterations: int = 30,
) -> FkResult:
    """Levenberg–Marquardt on ‖L(x) − L_meas‖², warm-started at ``initial_m`` (the previous pose).

    From a warm start one or two Gauss–Newton steps converge; the damping only matters after a jump.
    ``residual_bound_m`` is the RMS length residual above which the measurement is declared inconsistent.
    """
    w = np.asarray(winches_m, dtype=float)
    meas = np.asarray(lengths_m, dtype=float)
    x = np.asarray(initial_m, dtype=float).copy()
    if not (np.all(np.isfinite(meas)) and np.all(np.isfinite(x))):
        nan = np.full(3, np.nan)
        return FkResult(nan, np.full(len(meas), np.nan), math.inf, 0, False, False)
    lam = 1e-6

    def lengths_and_units(at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # One difference per evaluation: the lengths and the unit vectors (−∂L/∂x) together.
        d = w - at
        length = np.sqrt(np.einsum("ij,ij->i", d, d))
        return length, d / length[:, None]

    length, unit = lengths_and_units(x)
    r = length - meas
    cost = float(r @ r)
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - the count is reported
        jtj = unit.T @ unit  # J = −unit, so JᵀJ = unitᵀunit and Jᵀr = −unitᵀr
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), unit.T @ r)
        x_new = x + step
        length_new, unit_new = lengths_and_units(x_new)
        r_new = length_new - meas
        cost_new = float(r_new @ r_new)
        if cost_new <= cost:
            x, r, cost, unit = x_new, r_new, cost_new, unit_new
            lam = max(lam * 0.1, 1e-12)
            if math.sqrt(float(step @ step)) < step_tol_m:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    residual = -r
    rms = math.sqrt(cost / len(meas))
    return FkResult(x, residual, rms, it, converged, converged and rms <= residual_bound_m)


def quantisation_residual_bound_m(cfg: RigConfig, noise_m: float = 0.0, factor: float = 4.0) -> float:
    """A residual bound that quantisation and the stated noise never reach, but a slipped cable does.

    The uniform quantisation error has RMS q/√12; the bound leaves ``factor`` times that margin.
    """
    q = cfg.cable_length_per_count_m
    return factor * math.hypot(q / math.sqrt(12.0), noise_m) + 1e-9


@dataclass(frozen=True)
class EncoderMap:
    """Encoder counts ↔ cable length: ``L = L_home + (counts − counts_home) · 2πr / counts_per_rev``.

    Positive counts pay cable out. ``counts_home`` is what the encoders read at the home pose, whose
    lengths come from inverse kinematics; that is the homing offset.
    """

    home_lengths_m: np.ndarray
    home_counts: np.ndarray
    length_per_count_m: float

    @classmethod
    def homed(cls, cfg: RigConfig, counts_at_home: np.ndarray | None = None) -> EncoderMap:
        n = cfg.rig.n_winches
        counts = np.zeros(n, dtype=np.int64) if counts_at_home is None else np.asarray(counts_at_home)
        if counts.shape != (n,):
            raise ValueError(f"need {n} encoder readings to home, got shape {counts.shape}")
        lengths = cable_lengths(cfg.rig.winches_array, np.asarray(cfg.home.position_m))
        return cls(lengths, counts.astype(np.int64), cfg.cable_length_per_count_m)

    def lengths_m(self, counts: np.ndarray) -> np.ndarray:
        return (
            self.home_lengths_m
            + (np.asarray(counts, dtype=np.int64) - self.home_counts) * self.length_per_count_m
        )

    def counts(self, lengths_m: np.ndarray) -> np.ndarray:
        """The nearest whole counts for the given lengths (what an ideal encoder would read)."""
        delta = (np.asarray(lengths_m, dtype=float) - self.home_lengths_m) / self.length_per_count_m
        return self.home_counts + np.rint(delta).astype(np.int64)

    def rates_mps(self, counts_per_s: np.ndarray) -> np.ndarray:
        return np.asarray(counts_per_s, dtype=float) * self.length_per_count_m
