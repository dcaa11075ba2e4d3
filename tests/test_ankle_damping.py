import numpy as np

from minihumanoid.controllers.ankle_damping import AnkleDampingParams, damping_step, desired_sole_cops


def test_damping_step_yields_toward_the_desired_torque_bounded_and_recovers():
    params = AnkleDampingParams(damping_nm_s_rad=5.0, recovery_s=0.5, limit_rad=0.1)
    zero = np.zeros(4)
    # measured above desired on the loaded left ankle: its target is lowered; the swing right one is not moved
    step = damping_step(params, zero, np.zeros(4), np.array([1.0, -1.0, 1.0, 1.0]), (1.0, 0.0), 0.004)
    np.testing.assert_allclose(step, [-0.0008, 0.0008, 0.0, 0.0])
    # bounded, and an offset with no error decays
    big = damping_step(params, zero, np.full(4, 100.0), zero, (0.5, 0.5), 1.0)
    np.testing.assert_allclose(big, np.full(4, 0.1))
    decayed = damping_step(params, np.full(4, 0.05), zero, zero, (0.5, 0.5), 0.004)
    assert np.all(decayed < 0.05) and np.all(decayed > 0.0)


def test_sole_cops_share_the_zmp_and_stay_on_the_soles():
    soles = (np.array([0.0, 0.04]), np.array([0.0, -0.04]))
    cops = desired_sole_cops(soles, (0.0, 0.0), (0.5, 0.5), np.array([0.01, 0.005]), (0.1, 0.05), 0.9)
    np.testing.assert_allclose(0.5 * cops[0] + 0.5 * cops[1], [0.01, 0.005])
    far = desired_sole_cops(soles, (0.0, 0.0), (1.0, 0.0), np.array([0.2, 0.2]), (0.1, 0.05), 0.9)
    np.testing.assert_allclose(far[0], [0.045, 0.04 + 0.0225])
