"""High-gain observer (Section 5.5), (5.23)-(5.29), with saturated estimates against peaking.

The observer treats the plant as the chain of integrators of the normal form (B.16)-(B.18)
with the nonlinear terms a(z), b(z) and the input left out (a0 = b0 = 0, (5.27)):

    xhat' = A xhat + H (y - C xhat),  A = [[0 1 0], [0 0 1], [0 0 0]],  C = [1 0 0],
    H = [alpha_1/eps, alpha_2/eps^2, alpha_3/eps^3]                              (5.25)

(the measured quantity is the position, the first state: C = [1 0 0]; the printed
C = [0 0 1] contradicts (5.29), MODEL.md 8). With eps = 0.0025 and alpha = (5, 2.5, 1) the
eigenvalues of A - H C are the roots of s^3 + 5 s^2 + 2.5 s + 1 (5.26) divided by eps:
about -1799 and -100 +/- 160j rad/s.

Sampled implementation: exact discretisation over Ts with the measurement interpolated linearly
between samples (first-order hold), x_k = Phi x_{k-1} + Gam y_{k-1} + Lam (y_k - y_{k-1}), so the
estimate at t_k already uses y_k. (Forward Euler at 5 ms would be unstable: |1 - 1799 Ts| > 1.)
The estimates handed to the controller are clipped to a box of physically possible values
(`ESTIMATE_BOX`), which removes the peaking of the transient (Section 5.5).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .base import Estimate, Estimator, Measurement

HGO_EPS = 0.0025  # Section 5.5
HGO_ALPHA = (5.0, 2.5, 1.0)
# Saturation box of the estimates [x m, v m/s, a m/s^2] (M2's maximal-flow runs stay inside).
ESTIMATE_BOX = ((-2e-3, -0.5, -200.0), (27e-3, 0.5, 200.0))

A_CHAIN = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
C_POS = np.array([[1.0, 0.0, 0.0]])


def observer_gain(eps: float = HGO_EPS, alpha=HGO_ALPHA) -> np.ndarray:
    """H of (5.25)."""
    if not eps > 0:
        raise ValueError(f"high-gain observer eps must be > 0, got {eps}")
    a = np.asarray(alpha, dtype=float)
    if a.shape != (3,) or np.any(np.real(np.roots(np.concatenate([[1.0], a]))) >= 0):
        raise ValueError(f"alpha must give a Hurwitz s^3 + a1 s^2 + a2 s + a3 (5.26), got {alpha}")
    return np.array([a[0] / eps, a[1] / eps**2, a[2] / eps**3])


def transfer_matrix(eps: float = HGO_EPS, alpha=HGO_ALPHA):
    """(F, H) = (A - H C, H) of the continuous observer (5.27)-(5.28)."""
    H = observer_gain(eps, alpha)
    return A_CHAIN - np.outer(H, C_POS[0]), H


def discretise_foh(F, H, Ts: float):
    """(Phi, Gam, Lam) of x' = F x + H y with y linear between samples (exact)."""
    from scipy.linalg import expm

    n = F.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = F
    M[:n, n] = H
    M[n, n + 1] = 1.0 / Ts
    E = expm(M * Ts)
    return E[:n, :n], E[:n, n] , E[:n, n + 1]


class HighGainObserver(Estimator):
    """Linear high-gain observer (5.27), sampled every Ts, estimates clipped to `ESTIMATE_BOX`.

    Attributes:
        Phi, Gam, Lam: the discretisation (see the module docstring) for sample time ``Ts``.
        lo, hi: the saturation box of [x, v, a].
        eps, Ts: the design values (static, for the record).
    """

    Phi: Float[Array, "3 3"]
    Gam: Float[Array, "3"]
    Lam: Float[Array, "3"]
    lo: Float[Array, "3"]
    hi: Float[Array, "3"]
    eps: float = eqx.field(static=True, default=HGO_EPS)
    Ts: float = eqx.field(static=True, default=5e-3)

    @classmethod
    def design(cls, Ts: float = 5e-3, eps: float = HGO_EPS, alpha=HGO_ALPHA, box=ESTIMATE_BOX) -> "HighGainObserver":
        if not Ts > 0:
            raise ValueError(f"observer sample time must be > 0 s, got {Ts}")
        F, H = transfer_matrix(eps, alpha)
        Phi, Gam, Lam = discretise_foh(F, H, Ts)
        return cls(Phi=jnp.asarray(Phi), Gam=jnp.asarray(Gam), Lam=jnp.asarray(Lam),
                   lo=jnp.asarray(box[0], dtype=float), hi=jnp.asarray(box[1], dtype=float), eps=eps, Ts=Ts)  # fmt: skip

    def init(self, meas: Measurement, Ts) -> dict:
        y = meas.x_pst
        return {"xhat": jnp.stack([y, 0.0 * y, 0.0 * y]), "y": y}

    def update(self, state: dict, y) -> Array:
        """x_k from (x_{k-1}, y_{k-1}) and the new sample y_k (unsaturated)."""
        return self.Phi @ state["xhat"] + self.Gam * state["y"] + self.Lam * (y - state["y"])

    def __call__(self, state: dict, meas: Measurement, truth: Estimate, Ts):
        xhat = self.update(state, meas.x_pst)
        z = jnp.clip(xhat, self.lo, self.hi)
        est = Estimate(x=z[0], v=z[1], a=z[2], p_ch=meas.p_ch)
        return est, {"xhat": xhat, "y": meas.x_pst}
