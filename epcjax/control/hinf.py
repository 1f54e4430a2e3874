"""H-infinity position control with exact linearisation (Section 5.3.2), (5.7)-(5.8), Fig. 5.7.

Exact linearisation (B.21): u = (-L_f^3 h(x) + a* v) / (L_g L_f^2 h(x)) turns M2 into the chain of
integrators x_pst''' = a* v (B.23), so the design plant is G(s) = a*/s^3 with
a* = L_g L_f^2 h(x*) = 2.91e5 m/s^3 per kg/s (4.33) at x* (B.2): the pseudo-input v is the mass
flow [kg/s] that would give the same jerk at x*. (The thesis does not fix the unit of v; with
v in m/s^3, G = 1/s^3, the same weights penalise the reference-to-v channel through W_m so
heavily that the loop does not track: 77 % final value of a linear step, docs/control.md.) The
generalised plant (5.7), inputs [d, r, n, v], outputs [e, z_e, r_w, y]:

    e   = W_m v                                 (multiplicative input uncertainty, Delta_m)
    z_e = W_e (G (v + d) - T_ry W_cmd r)        (model-matching tracking error)
    r_w = W_cmd r                               (the reference in metres, to K)
    y   = -G (v + d) - W_n n                    (negative measured position, to K)

with the weights of Section 5.3.2 as printed (MODEL.md 8): T_ry = 1/(tau^2 s^2 + 2 zeta tau s + 1),
tau = 0.01, zeta = 1.7; W_e = 5e3 (s/1e2 + 1)/(s + 1); W_n = 1e-5 (s/1e2 + 1)/(s/1e4 + 1);
W_m = 5 (s/1e2 + 1)/(s/1e3 + 1); W_cmd = 1e-2. ``control.hinfsyn`` (slycot sb10ad) gives the
2-input controller K = [K_r K_y] (8th order here); it is reduced by balanced truncation
(``control.balred``, Hankel singular values, as the thesis' ``reduce``) to 5th order and
discretised at Ts with the Tustin rule.

Note on gamma: with W_m(0) = 5 the robust-stability channel alone forces ||M11|| >= 5 for any
controller with integral action (T_i(0) = 1), so the thesis' gamma = 0.34 cannot come from the
printed weights; we report the gamma these weights give (docs/control.md).

High-gain anti-windup (Fig. 5.7): the difference between the controller's pseudo-input and the
one the saturated mass flow realises, X (v - v_sat), is subtracted from the controller's
reference input in the state update; X is chosen so that the saturated controller
A_k - X B_k,r C_k is Schur stable with the smallest spectral radius.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..models import M2, make_model
from .base import Command, Estimate, Measurement, PositionController, RefSample, flow_limits
from .normal_form import lie_a, lie_b

HINF_X = 5.0  # anti-windup gain [m per kg/s], tuned on M2 (epcjax.control.tuning.tune_hinf, docs/control.md)
# Weight of the state-dependent cancellation term L_f^3 h in the linearising law (1 = exact
# linearisation (B.21)). At 5 ms ZOH the full cancellation of the lightly damped pneumatic mode
# (~ -120 +/- 380j rad/s at low stroke) destabilises the sampled loop below ~4 mm; 0.8 (with 0.85) minimises the
# largest spectral radius of the sampled, linearised loop over 0.25-10 mm (0.977; `sampled_radius`, docs/control.md).
HINF_BETA = 0.8
HINF_WEIGHTS = dict(tau=0.01, zeta=1.7, We=(5e3, 1e2, 1.0), Wn=(1e-5, 1e2, 1e4), Wm=(5.0, 1e2, 1e3), Wcmd=1e-2)


def _lead(k, w_zero, w_pole):
    """k (s/w_zero + 1) / (s/w_pole + 1) as a python-control transfer function."""
    import control as ct

    return ct.tf([k / w_zero, k], [1.0 / w_pole, 1.0])


def plant_gain(model: M2 | None = None) -> float:
    """a* = L_g L_f^2 h(x*) [m/s^3 per kg/s] (4.33) at x* (B.2)."""
    from .base import X_STAR

    model = make_model("m2") if model is None else model
    return float(lie_a(model, jnp.asarray(X_STAR)))


def generalized_plant(weights: dict | None = None, gain: float | None = None):
    """The generalised plant P of (5.7) (python-control StateSpace, minimal), inputs
    [d, r, n, v], outputs [e, z_e, r_w, y], G = gain/s^3 (default a*)."""
    import control as ct

    w = HINF_WEIGHTS if weights is None else {**HINF_WEIGHTS, **weights}
    gain = plant_gain() if gain is None else gain
    s = ct.tf("s")
    G = ct.tf([gain], [1.0, 0.0, 0.0, 0.0])
    Try = 1 / (w["tau"] ** 2 * s**2 + 2 * w["zeta"] * w["tau"] * s + 1)

    def blk(tf, i, o, name):
        q = ct.ss(tf)
        return ct.ss(q.A, q.B, q.C, q.D, inputs=[i], outputs=[o], name=name)

    blocks = [
        blk(G, "ug", "xg", "G"), blk(Try, "rw", "xd", "Try"), blk(_lead(*w["We"]), "err", "ze", "We"),
        blk(_lead(*w["Wn"]), "n", "nw", "Wn"), blk(_lead(*w["Wm"]), "v", "e", "Wm"),
        ct.summing_junction(inputs=["v", "d"], output="ug", name="su"),
        ct.summing_junction(inputs=["xg", "-xd"], output="err", name="se"),
        ct.summing_junction(inputs=["-xg", "-nw"], output="y", name="sy"),
        ct.ss([], [], [], [[w["Wcmd"]]], inputs=["r"], outputs=["rw"], name="Wcmd"),
    ]  # fmt: skip
    P = ct.interconnect(blocks, inplist=["d", "r", "n", "v"], outlist=["e", "ze", "rw", "y"])
    return ct.minreal(P, verbose=False)


def d2c_bilinear(sys_d, Ts: float):
    """The w-plane (inverse Tustin, w = (2/Ts)(z-1)/(z+1)) equivalent of a discrete system: same
    transfer function, so the same H-inf norm; `control.c2d(., Ts, "tustin")` maps back exactly."""
    import control as ct

    if not (np.isfinite(float(Ts)) and float(Ts) > 0):
        raise ValueError(f"d2c_bilinear sample time Ts must be finite and > 0 s, got {Ts!r}")
    A, B, C, D = (np.asarray(m, dtype=float) for m in (sys_d.A, sys_d.B, sys_d.C, sys_d.D))
    n = A.shape[0]
    alpha = 2.0 / Ts
    M = np.linalg.inv(A + np.eye(n))
    return ct.ss(alpha * M @ (A - np.eye(n)), np.sqrt(2 * alpha) * M @ B, np.sqrt(2 * alpha) * C @ M, D - C @ M @ B)


def _hinfsyn_bisection(P, nmeas: int, ncon: int, gamma0: float = 1e4):
    """slycot sb10ad with plain bisection from ``gamma0`` (job=1): on the w-plane plant it reaches
    the same gamma as ``control.hinfsyn`` (job=3 from 1e100) 20-100x faster."""
    import control as ct
    from slycot import sb10ad

    A, B, C, D = (np.asarray(m, dtype=float) for m in (P.A, P.B, P.C, P.D))
    out = sb10ad(A.shape[0], B.shape[1], C.shape[0], ncon, nmeas, gamma0, A, B, C, D, job=1)
    return ct.ss(out[1], out[2], out[3], out[4]), float(out[0])


def _check_order_ts(order, Ts, allow_none: bool = False) -> None:
    """ValueError unless ``order`` is an integer >= 1 and ``Ts`` > 0 s (or None where allowed)."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"H-inf controller order must be an integer >= 1, got {order!r}")
    if Ts is None and allow_none:
        return
    try:
        ts = float(Ts)
    except (TypeError, ValueError):
        raise ValueError(f"H-inf sample time Ts must be a number > 0 s, got {Ts!r}") from None
    if not (np.isfinite(ts) and ts > 0):
        raise ValueError(f"H-inf sample time Ts must be finite and > 0 s, got {Ts!r}")


def synthesize(order: int = 5, weights: dict | None = None, gain: float | None = None, Ts: float | None = None):
    """hinfsyn on (5.7), then balanced truncation to ``order`` states.

    ``Ts`` given: sampled-data design - the generalised plant is discretised with a zero-order
    hold on v (the controller's actual output path) and mapped to the w-plane (`d2c_bilinear`),
    where the continuous hinfsyn gives the discrete H-inf optimum; the controller returned is the
    w-plane one (Tustin maps it back). ``Ts=None``: the continuous design of the thesis (which,
    Tustin-discretised at 5 ms, does not stabilise the sampled triple integrator: docs/control.md).

    Returns dict(P, K_full, K, gamma, norms_slow, norms_reduced) with the H-inf norms of M11 (RS,
    d -> e), M22 (NP, [r, n] -> z_e) and the whole closed loop (5.8) for the controller with its
    one ultra-fast mode residualised (`residualize_fast`; the raw hinfsyn controller's loop is
    numerically ill-conditioned) and for the reduced one.
    """
    import control as ct

    _check_order_ts(order, Ts, allow_none=True)
    P = generalized_plant(weights, gain)
    if Ts is None:
        K_full, _, gamma, _ = ct.hinfsyn(P, 2, 1)
    else:
        P = d2c_bilinear(ct.c2d(P, Ts, method="zoh"), Ts)
        K_full, gamma = _hinfsyn_bisection(P, 2, 1)
    K_slow = residualize_fast(K_full)
    K = ct.balred(K_slow, order) if order < K_slow.nstates else K_slow

    def norms(Kc):
        M = P.lft(Kc, 1, 2)  # inputs [d, r, n], outputs [e, z_e]
        return {"RS_M11": float(ct.norm(M[0, 0], "inf")), "NP_M22": float(ct.norm(M[1, 1:], "inf")),
                "all": float(ct.norm(M, "inf")), "stable": bool(np.all(np.real(M.poles()) < 0))}  # fmt: skip

    return {"P": P, "K_full": K_full, "K": K, "gamma": float(gamma), "norms_slow": norms(K_slow),
            "norms_reduced": norms(K), "order_full": int(K_full.nstates), "order_slow": int(K_slow.nstates),
            "hsv": np.asarray(ct.hankel_singular_values(K_slow)).tolist()}  # fmt: skip


def residualize_fast(K, w_max: float = 1e5):
    """Replace the modes of ``K`` faster than ``w_max`` [rad/s] by their static gain (singular
    perturbation). hinfsyn returns one mode near -4e11 rad/s (from the nearly singular D12
    direction); Tustin would map it to z = -1, and a 5 ms controller cannot realise it anyway."""
    import control as ct
    from scipy.linalg import schur, solve_sylvester

    A, B, C, D = (np.asarray(m, dtype=float) for m in (K.A, K.B, K.C, K.D))
    T, Q, n_slow = schur(A, output="real", sort=lambda re, im: abs(complex(re, im)) < w_max)
    if n_slow == A.shape[0]:
        return K
    T11, T12, T22 = T[:n_slow, :n_slow], T[:n_slow, n_slow:], T[n_slow:, n_slow:]
    X = solve_sylvester(T11, -T22, -T12)  # W = [[I, X], [0, I]] block-diagonalises T
    n = A.shape[0]
    W = np.eye(n)
    W[:n_slow, n_slow:] = X
    Bt = np.linalg.solve(W, Q.T @ B)
    Ct = C @ Q @ W
    B1, B2, C1, C2 = Bt[:n_slow], Bt[n_slow:], Ct[:, :n_slow], Ct[:, n_slow:]
    D_new = D - C2 @ np.linalg.solve(T22, B2)
    return ct.ss(T11, B1, C1, D_new)


def _aw_gain(Ak, Bk_r, Ck) -> tuple[float, float]:
    """X > 0 minimising the spectral radius of Ak - X Bk_r Ck (the controller in saturation)."""
    best = (0.0, float(np.max(np.abs(np.linalg.eigvals(Ak)))))
    for X in np.logspace(-8, 2, 401):
        rho = float(np.max(np.abs(np.linalg.eigvals(Ak - X * np.outer(Bk_r, Ck)))))
        if rho < best[1]:
            best = (float(X), rho)
    return best


class HInfController(PositionController):
    """Discrete H-inf controller on the exactly linearised M2 with high-gain anti-windup.

    Attributes:
        model: the design model (M2, nominal) for L_f^3 h, L_g L_f^2 h (B.22), (4.33).
        Ak, Bk, Ck, Dk: the discrete controller, inputs [x_ref, -x_pst] [m], output v [kg/s].
        gain: a* [m/s^3 per kg/s], the design plant's gain.
        X: anti-windup gain [m per kg/s].
        beta: weight of L_f^3 h in the linearising law (1: exact linearisation (B.21)) [-].
        x_ss: controller state at rest per metre of stroke (initialisation at a rest state).
        gamma, order: synthesis result (static, for the record).
    """

    model: M2
    Ak: Float[Array, "n n"]
    Bk: Float[Array, "n 2"]
    Ck: Float[Array, " n"]
    Dk: Float[Array, "2"]
    gain: Float[Array, ""]
    X: Float[Array, ""]
    x_ss: Float[Array, " n"]
    beta: Float[Array, ""] = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=HINF_BETA)
    gamma: float = eqx.field(static=True, default=float("nan"))
    order: int = eqx.field(static=True, default=0)

    @classmethod
    def design(cls, Ts: float = 5e-3, order: int = 5, model: M2 | None = None, weights: dict | None = None,
               X: float | None = HINF_X, beta: float = HINF_BETA, sampled: bool = True) -> "HInfController":  # fmt: skip
        """Synthesise (host side, python-control + slycot), reduce, discretise (Tustin). ``X=None``
        picks the X that minimises the spectral radius of the saturated controller; ``sampled``:
        the sampled-data (w-plane) design at ``Ts`` (`synthesize`), else the continuous one."""
        import control as ct

        _check_order_ts(order, Ts)
        model = make_model("m2") if model is None else model
        gain = plant_gain(model)
        syn = synthesize(order, weights, gain, Ts if sampled else None)
        Kd = ct.c2d(syn["K"], Ts, method="tustin")
        Ak, Bk, Ck, Dk = (np.asarray(m, dtype=float) for m in (Kd.A, Kd.B, Kd.C, Kd.D))
        if X is None:
            X, _ = _aw_gain(Ak, Bk[:, 0], Ck[0])
        # rest at stroke x0: inputs [x0, -x0], v = 0 -> solve [(I - Ak); Ck] xs = [Bk u0; -Dk u0]
        u0 = np.array([1.0, -1.0])
        n = Ak.shape[0]
        lhs = np.vstack([np.eye(n) - Ak, Ck])
        rhs = np.concatenate([Bk @ u0, -Dk @ u0])
        x_ss = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        return cls(model=model, Ak=jnp.asarray(Ak), Bk=jnp.asarray(Bk), Ck=jnp.asarray(Ck[0]), Dk=jnp.asarray(Dk[0]),
                   gain=jnp.asarray(gain), X=jnp.asarray(float(X)), x_ss=jnp.asarray(x_ss), beta=beta, gamma=syn["gamma"],
                   order=n)  # fmt: skip

    def init(self, est: Estimate, ref: RefSample) -> Array:
        return self.x_ss * est.x

    def __call__(self, xk, est: Estimate, ref: RefSample, meas: Measurement, Ts):
        u_in = jnp.stack([ref.r, -est.x])
        v = jnp.dot(self.Ck, xk) + jnp.dot(self.Dk, u_in)
        x_full = jnp.stack([est.p_ch, est.v, est.x])
        Lf3, LgLf2 = lie_b(self.model, x_full), lie_a(self.model, x_full)
        u = (self.gain * v - self.beta * Lf3) / LgLf2  # (B.21) (beta = 1: exact)
        lo, hi = flow_limits(self.model, meas.p_ch, meas.p_sup)
        u_sat = jnp.clip(u, lo, hi)
        dv = v - (self.beta * Lf3 + LgLf2 * u_sat) / self.gain  # pseudo-input lost to saturation [kg/s]
        xk_next = self.Ak @ xk + self.Bk @ (u_in - jnp.stack([self.X * dv, 0.0]))  # Fig. 5.7
        return Command(sigma_raw=u, sigma=u_sat, sigma_min=lo, sigma_max=hi, s=jnp.zeros(())), xk_next


@eqx.filter_jit
def _linearisation(model: M2, y):
    """(A, B, a, grad L_f^3 h) of M2 at state ``y`` ((B.3)-(B.4), (4.33), (B.22))."""
    import jax

    return jax.jacfwd(model.f)(y), model.g(y).reshape(3, 1), lie_a(model, y), jax.grad(lambda q: lie_b(model, q))(y)


def sampled_radius(ctrl: HInfController, x_ops, Ts: float = 5e-3, model: M2 | None = None) -> np.ndarray:
    """Spectral radius of the sampled closed loop (plant M2 linearised at the rest state of each
    stroke in ``x_ops`` [m], ZOH over ``Ts`` [s], the linearised law u = (a* v - beta L_f^3 h)/
    L_g L_f^2 h, the discrete controller) - < 1: locally stable at that stroke."""
    import jax
    from scipy.linalg import expm

    from .loop import rest_state

    model = ctrl.model if model is None else model
    Ak, Bk, Ck, Dk = (np.asarray(m, dtype=float) for m in (ctrl.Ak, ctrl.Bk, ctrl.Ck, ctrl.Dk))
    gain, beta = float(ctrl.gain), float(ctrl.beta)
    xs = jnp.atleast_1d(jnp.asarray(x_ops, dtype=float))
    ys = jax.vmap(lambda x: rest_state(model, x))(xs)
    lin = jax.vmap(lambda y: _linearisation(model, y))(ys)
    Cx = np.array([[0.0, 0.0, 1.0]])
    out = []
    for A, B, a, g in zip(*(np.asarray(v) for v in lin)):
        M = np.zeros((4, 4))
        M[:3, :3], M[:3, 3:] = A, B
        E = expm(M * Ts)  # ZOH
        Ad, Bd = E[:3, :3], E[:3, 3:]
        du_x = (gain * (-Dk[1] * Cx) - beta * g.reshape(1, 3)) / a
        du_k = gain / a * Ck.reshape(1, -1)
        Acl = np.block([[Ad + Bd @ du_x, Bd @ du_k], [-Bk[:, 1:2] @ Cx, Ak]])
        out.append(float(np.max(np.abs(np.linalg.eigvals(Acl)))))
    return np.asarray(out)
