"""M0's block rates (the split scheme's pieces, `epcjax.solvers._waveform`) against the rows of `vector_field`."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from epcjax.control.loop import Metered


def _state(draw):
    """A random M0 state in its physical ranges: currents 0..4 A, armature velocities +-0.5 m/s,
    strokes -5 um..1.05 mm (both contact bands), chamber 1..10 bar, piston +-0.3 m/s, 0..40 mm."""
    i = [draw(st.floats(0.0, 4.0)) for _ in range(4)]
    v = [draw(st.floats(-0.5, 0.5)) for _ in range(4)]
    x = [draw(st.floats(-5e-6, 1.05e-3)) for _ in range(4)]
    p_ch = draw(st.floats(1.0e5, 10.0e5))
    x_pst = draw(st.floats(0.0, 0.04))
    T = draw(st.floats(250.0, 350.0))
    V = 3.5e-5 + 4.0e-3 * x_pst  # about the chamber volume: m_ch from p_ch at a temperature T
    m_ch = p_ch * V / (287.14 * T)
    y = [q for k in range(4) for q in (i[k], v[k], x[k])] + [m_ch, p_ch, draw(st.floats(-0.3, 0.3)), x_pst]
    return np.asarray(y)


@st.composite
def states_and_duties(draw):
    return _state(draw), np.asarray([draw(st.sampled_from([0.0, 1.0, draw(st.floats(0.0, 1.0))])) for _ in range(4)])


@given(states_and_duties())
def test_valve_block_rates_are_the_valve_rows(models, case):
    """Each valve's block rates, from its own states, duty and p_ch alone (the valve index
    traced, as under the split scheme's vmap), are rows 3k..3k+2 of the full vector field."""
    y, md = case
    m0 = models["m0"]
    f = np.asarray(m0.vector_field(0.0, jnp.asarray(y), jnp.asarray(md)))
    blocks = jax.vmap(lambda k, z, d: m0.valve_block_rates(k, z, d, y[13]))(
        jnp.arange(4), jnp.asarray(y[:12].reshape(4, 3)), jnp.asarray(md)
    )
    np.testing.assert_allclose(np.asarray(blocks).reshape(-1), f[:12], rtol=1e-12, atol=1e-12 * np.abs(f[:12]).max())


@given(states_and_duties())
def test_chamber_block_rates_need_only_the_strokes_and_match_the_meters(models, case):
    """The chamber/piston block rates computed from the four strokes and the chamber states
    alone equal rows 12..15 of the full vector field, whatever the valve currents, velocities
    and duties (random ones here): the split scheme's chamber block may ignore them. Its flows
    are the metered plant's meter rates. Both sides share the model's chamber equations, so this
    checks the decomposition, not the physics (that is test_peers' independent M0 and
    test_m0_balances' flow laws)."""
    y, md = case
    m0 = models["m0"]
    f = np.asarray(m0.vector_field(0.0, jnp.asarray(y), jnp.asarray(md)))
    rates, sigma = m0.chamber_block_rates(jnp.asarray(y[2:12:3]), jnp.asarray(y[12:]))
    np.testing.assert_allclose(np.asarray(rates), f[12:], rtol=1e-12, atol=1e-300)
    meters = np.asarray(Metered(m0).meter_rates(0.0, jnp.asarray(y), jnp.asarray(md)))
    np.testing.assert_allclose(np.asarray(sigma), meters, rtol=1e-12, atol=1e-300)
