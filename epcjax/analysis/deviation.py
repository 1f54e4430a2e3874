"""Model-deviation indices of the thesis: (2.76)-(2.78), (3.2)-(3.3).

``l2_deviation(t, y_ref, y)`` is the L2 index (3.3) in percent:

    eps = 100 sqrt( 1/T int_0^T ((y_ref(t) - y(t)) / mean(y_ref))^2 dt ),

with ``mean(y_ref) = 1/T int y_ref dt`` the integral mean of the reference signal. Integrals
are trapezoidal on the common output grid. The total (2.78)/(3.2) is the root sum of squares.
"""

from __future__ import annotations

import jax.numpy as jnp


def _time_mean(t, f):
    T = t[-1] - t[0]
    return jnp.trapezoid(f, t, axis=0) / T


def l2_deviation(t, y_ref, y):
    """(3.3) in % on a common time grid ``t`` [s]; works along axis 0 for (n_t, ...) arrays."""
    t = jnp.asarray(t)
    y_ref, y = jnp.asarray(y_ref), jnp.asarray(y)
    mean_ref = _time_mean(t, y_ref)
    return 100.0 * jnp.sqrt(_time_mean(t, ((y_ref - y) / mean_ref) ** 2))


def total_deviation(*eps):
    """(2.78), (3.2): sqrt(sum eps_i^2) of partial deviations in %."""
    return jnp.sqrt(sum(jnp.asarray(e) ** 2 for e in eps))
