"""The environment's reward under sensor noise: it scores the true tracking error, not the measured one."""
import jax
import jax.numpy as jnp
import numpy as np

from auvjax import closed_loop as cl
from auvjax import env as envlib
from auvjax.dynamics import ssa
from auvjax.sensors import SensorConfig


def test_the_reward_reads_the_true_error_under_sensor_noise():
    """With a large constant sensor bias (std 2 m, 2 m, 0.3 rad) and a zero action, the reward after a step is
    -(e' Q e) of the TRUE error (the plant's eta against the reference), and info's sq_err the same, while the
    measured error differs from it by the bias. Catches a reward (or the loop's e_true) computed from the measured
    pose: the agent would be paid for fooling its own sensors."""
    sim = cl.SimConfig(start="on-reference", horizon=2.0,
                       sensors=SensorConfig(sensor_noise=True, eta_bias=(2.0, 2.0, 0.3)))
    cfg = envlib.EnvConfig(sim=sim, q_weight=(1.0, 2.0, 3.0))
    _, state = envlib.reset(jax.random.key(1), cfg)
    _, after, reward, *_, info = envlib.step(jax.random.key(2), state, jnp.zeros(3), cfg)
    eta, eta_d = np.asarray(after.loop.plant.eta), np.asarray(after.meas.eta_d)
    e_true = np.array([eta[0] - eta_d[0], eta[1] - eta_d[1], float(ssa(eta[2] - eta_d[2]))])
    assert np.min(np.abs(np.asarray(after.meas.trk.e) - e_true)) > 0.05  # the sensors do lie
    np.testing.assert_allclose(float(reward), -np.sum(np.array([1.0, 2.0, 3.0]) * e_true**2), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(info["sq_err"]), e_true**2, rtol=1e-5)
