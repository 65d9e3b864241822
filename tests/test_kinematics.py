from __future__ import annotations

import numpy as np

from cdpr_hil import kinematics as kin
from cdpr_hil.config import RigConfig


def test_ik_lengths_and_rates(cfg: RigConfig) -> None:
    w = cfg.rig.winches_array
    home = np.asarray(cfg.home.position_m)
    np.testing.assert_allclose(kin.cable_lengths(w, home), np.sqrt(0.75))
    v = np.array([0.1, -0.2, 0.3])
    eps = 1e-7
    fd = (kin.cable_lengths(w, home + eps * v) - kin.cable_lengths(w, home - eps * v)) / (2 * eps)
    np.testing.assert_allclose(kin.cable_rates(w, home, v), fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(kin.velocity_from_rates(w, home, kin.cable_rates(w, home, v)), v, atol=1e-12)


def test_fk_round_trips_ik_under_quantisation_and_noise(cfg: RigConfig, poses, rng) -> None:
    w = cfg.rig.winches_array
    enc = kin.EncoderMap.homed(cfg, counts_at_home=np.array([100, -2000, 0, 123456]))
    noise_m = 2 * cfg.cable_length_per_count_m
    bound = kin.quantisation_residual_bound_m(cfg, noise_m=noise_m)
    prev = np.asarray(cfg.home.position_m)
    for x in poses:
        lengths = kin.cable_lengths(w, x) + rng.normal(scale=noise_m, size=4)
        measured = enc.lengths_m(enc.counts(lengths))
        fk = kin.forward_kinematics(w, measured, prev, residual_bound_m=bound)
        assert fk.ok, fk
        # Four cables of ~20 µm resolution and noise: the pose is good to well under a millimetre.
        assert np.linalg.norm(fk.position_m - x) < 5e-4
        prev = fk.position_m


def test_fk_flags_an_inconsistent_cable(cfg: RigConfig, poses) -> None:
    w = cfg.rig.winches_array
    bound = kin.quantisation_residual_bound_m(cfg)
    for x in poses[:5]:
        lengths = kin.cable_lengths(w, x)
        lengths[2] += 0.01  # a slipped cable (or a bad encoder) on winch 3: 1 cm
        fk = kin.forward_kinematics(w, lengths, x, residual_bound_m=bound)
        assert fk.converged and not fk.consistent and not fk.ok
        # Least squares absorbs most of the slip into the pose; what is left is still far above the bound.
        assert fk.rms_residual_m > 50 * bound


def test_fk_non_finite_input_is_not_ok(cfg: RigConfig) -> None:
    fk = kin.forward_kinematics(cfg.rig.winches_array, np.array([0.8, np.nan, 0.8, 0.8]), np.zeros(3), 1e-3)
    assert not fk.ok and not np.any(np.isfinite(fk.position_m))


def test_fk_recovers_from_a_far_initial_guess(cfg: RigConfig) -> None:
    w = cfg.rig.winches_array
    x = np.array([0.3, -0.25, -0.85])
    fk = kin.forward_kinematics(w, kin.cable_lengths(w, x), np.array([-0.3, 0.3, -0.2]), 1e-6)
    assert fk.ok
    np.testing.assert_allclose(fk.position_m, x, atol=1e-9)


def test_velocity_is_the_pseudo_inverses_also_in_the_winches_plane(cfg: RigConfig, poses, rng) -> None:
    """The normal equations off the winches' plane, the SVD on it (where ∂L/∂x loses its vertical rank)."""
    w = cfg.rig.winches_array
    for x in [*poses[:5], np.array([0.1, -0.2, float(w[0, 2])])]:
        rates = rng.normal(size=4)
        pinv = np.linalg.pinv(kin.length_jacobian(w, x)) @ rates
        np.testing.assert_allclose(kin.velocity_from_rates(w, x, rates), pinv, rtol=1e-9, atol=1e-12)


def test_fk_a_payload_at_a_winch_is_not_ok(cfg: RigConfig) -> None:
    w = cfg.rig.winches_array
    fk = kin.forward_kinematics(w, kin.cable_lengths(w, w[0]), w[0].copy(), 1e-3)
    assert not fk.ok


def test_encoder_map_homing_offset(cfg: RigConfig) -> None:
    enc = kin.EncoderMap.homed(cfg, counts_at_home=np.array([10, 20, 30, 40]))
    np.testing.assert_allclose(enc.lengths_m(np.array([10, 20, 30, 40])), enc.home_lengths_m)
    one_rev = np.array([10, 20, 30, 40]) + cfg.encoder.counts_per_rev
    np.testing.assert_allclose(
        enc.lengths_m(one_rev) - enc.home_lengths_m, 2 * np.pi * cfg.rig.winch_radius_m
    )
    np.testing.assert_array_equal(enc.counts(enc.lengths_m(one_rev)), one_rev)
