"""LQ servo position control (Section 5.3.1), (5.1)-(5.6), on the linearisation at x* (B.1)-(B.4).

The design model M2 is linearised at x* = [2.8987e5 Pa, 0, 6.071e-3 m] (B.2):
dx/dt = A (x - x*) + B sigma_v (B.3)-(B.4) (computed with ``jax.jacfwd`` of ``M2.f``; the cubic
Fl2 holds dFl2/dx(x*) = 2.4e4 N/m exactly). The servo adds the integral of the tracking error,
z' = x_ref - x_pst (5.2)-(5.3), and u = -[K_r K_z] [x - x*; z] with [K_r K_z] = R^-1 B1^T P,
P the stabilising solution of the CARE (5.5) (``scipy.linalg.solve_continuous_are``).

Sampled implementation: u_k from the state at t_k, z integrated by forward Euler over Ts. Anti-
windup (Section 5.3.1): conditional integration - z is frozen while the demand is saturated and
the error would drive it further into saturation.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..models import M2, make_model
from .base import X_STAR, Command, Estimate, Measurement, PositionController, RefSample, flow_limits

# Tuned Q (docs/control.md, "LQ tuning"), SI units, with R = 1 (kg/s)^-2:
# Q = diag(q_p [1/Pa^2], q_v [(s/m)^2], q_x [1/m^2], q_z [1/(m s)^2]).
LQ_Q_DEFAULT = (0.0, 0.0, 1e2, 1e5)


def linearise(model: M2, x_op=None):
    """(A, B) of (B.3)-(B.4) at ``x_op`` (default x* (B.2)) as numpy arrays."""
    x_op = jnp.asarray(X_STAR if x_op is None else x_op, dtype=float)
    A = np.asarray(jax.jacfwd(model.f)(x_op))
    B = np.asarray(model.g(x_op)).reshape(3, 1)
    return A, B


def augmented(A, B):
    """(A_bar, B1, B2) of the servo (5.3): states [x; z], z' = x_ref - x_pst (C_p = [0 0 1])."""
    Cp = np.array([[0.0, 0.0, 1.0]])
    Ab = np.block([[A, np.zeros((3, 1))], [-Cp, np.zeros((1, 1))]])
    B1 = np.vstack([B, np.zeros((1, 1))])
    B2 = np.vstack([np.zeros((3, 1)), np.ones((1, 1))])
    return Ab, B1, B2


def care_gain(Ab, B1, Q, R):
    """K = R^-1 B1^T P with P the stabilising solution of the CARE (5.5); returns (K, P)."""
    from scipy.linalg import solve_continuous_are

    P = solve_continuous_are(Ab, B1, Q, R)
    K = np.linalg.solve(R, B1.T @ P)
    return K, P


def care_residual(Ab, B1, Q, R, P) -> float:
    """max |P A + A^T P - P B1 R^-1 B1^T P + Q| relative to max |Q| (5.5)."""
    res = P @ Ab + Ab.T @ P - P @ B1 @ np.linalg.solve(R, B1.T @ P) + Q
    return float(np.max(np.abs(res)) / max(np.max(np.abs(Q)), 1e-300))


class LQServo(PositionController):
    """LQ servo (5.4): u = -K_r (x - x*) - K_z z, z = int (x_ref - x_pst) dt, with anti-windup.

    Attributes:
        model: the design model (M2, nominal parameters).
        K: [K_p, K_v, K_x, K_z] (SI: kg/s per Pa, per m/s, per m, per m s).
        x_op: the linearisation point x* (B.2) [Pa, m/s, m].
        Q: the diagonal of Q (for the record); R: the scalar R.
        anti_windup: freeze the integrator while saturated (static).
    """

    model: M2
    K: Float[Array, "4"]
    x_op: Float[Array, "3"]
    Q: Float[Array, "4"]
    R: Float[Array, ""]
    anti_windup: bool = eqx.field(static=True, default=True)

    @classmethod
    def design(cls, model: M2 | None = None, Q=LQ_Q_DEFAULT, R: float = 1.0, x_op=None,
               anti_windup: bool = True) -> "LQServo":  # fmt: skip
        """Solve the CARE for the servo of ``model`` linearised at ``x_op`` (numpy, host side)."""
        model = make_model("m2") if model is None else model
        Qd = np.asarray(Q, dtype=float)
        if Qd.shape != (4,) or np.any(Qd < 0) or not np.all(np.isfinite(Qd)):
            raise ValueError(f"LQ Q must be 4 non-negative diagonal entries [q_p, q_v, q_x, q_z], got {Q}")
        if not (np.isfinite(R) and R > 0):
            raise ValueError(f"LQ R must be > 0, got {R}")
        A, B = linearise(model, x_op)
        Ab, B1, _ = augmented(A, B)
        K, _ = care_gain(Ab, B1, np.diag(Qd), np.array([[R]]))
        x_op = np.asarray(X_STAR if x_op is None else x_op, dtype=float)
        return cls(model=model, K=jnp.asarray(K[0]), x_op=jnp.asarray(x_op), Q=jnp.asarray(Qd),
                   R=jnp.asarray(float(R)), anti_windup=anti_windup)  # fmt: skip

    def closed_loop_matrix(self) -> np.ndarray:
        """A_bar - B1 K of the continuous servo (5.6) (must be Hurwitz)."""
        A, B = linearise(self.model, self.x_op)
        Ab, B1, _ = augmented(A, B)
        return Ab - B1 @ np.asarray(self.K).reshape(1, 4)

    def init(self, est: Estimate, ref: RefSample) -> Array:
        return jnp.zeros(())

    def __call__(self, z, est: Estimate, ref: RefSample, meas: Measurement, Ts):
        dx = jnp.stack([est.p_ch, est.v, est.x]) - self.x_op
        u = -jnp.dot(self.K[:3], dx) - self.K[3] * z  # (5.4)
        lo, hi = flow_limits(self.model, meas.p_ch, meas.p_sup)
        u_sat = jnp.clip(u, lo, hi)
        e = ref.r - est.x  # (5.2)
        z_next = z + Ts * e
        if self.anti_windup:
            du = -self.K[3] * e  # direction in which integrating moves u
            winding = ((u > hi) & (du > 0)) | ((u < lo) & (du < 0))
            z_next = jnp.where(winding, z, z_next)
        zero = jnp.zeros(())
        return Command(sigma_raw=u, sigma=u_sat, sigma_min=lo, sigma_max=hi, s=zero), z_next
