"""Equilibria of M2 and their stability: (4.15)-(4.28), Fig. 4.1, Appendix B, the Section 6.3 question.

With the valves closed (sigma_v = 0) an equilibrium of M2 (3.18) has v = 0 and the force balance
(p - p_amb) A_pst = Fl2(x) (3.20); f1 = -p v A_pst / V vanishes with v. The equilibria form one
curve p*(x) in the pressure-position plane, the same for every dead volume V_d; their stability
depends on V_d. At an equilibrium the Jacobian (B.3) has the characteristic polynomial
lambda^3 + a1 lambda^2 + a2 lambda (4.18)-(4.21), a1 = k_pst/m_pst,
a2 = (dFl2/dx + p* A_pst^2 / V*) / m_pst, so

* one eigenvalue is always 0 - the direction along the curve: with sigma_v = 0 the gas mass
  m_gas = p V / (R T_amb) is conserved (d(pV)/dt = 0 by (3.19)), every trajectory stays on its
  level set and the equilibria are not isolated in R^3;
* the other two have negative real parts iff (4.25) holds: dFl2/dx + p* A_pst^2 / V* > 0.

Classes used here (`classify`): **stable** - (4.25) > 0: asymptotically stable on its gas-mass
level set (the thesis' "marginally stable": Lyapunov stable in R^3 with the zero pole);
**unstable** - (4.25) < 0: a real positive eigenvalue; **marginal** - |(4.25)| within
``marginal_rtol`` of its terms: a fold point with a double zero eigenvalue. The eigenvalues of
``jax.jacfwd`` of the vector field give the same classes independently (both are returned).

Section 6.3 asks whether the system has a pitchfork bifurcation: three equilibria along a
trajectory where (4.25) fails, one where it holds. Along a trajectory with closed valves the
gas mass is fixed, so the equilibria on it are the roots x of

    G(x) = p*(x) V(x) / (R T_amb) - m_gas,   with  G'(x) = V(x) / (A_pst R T_amb) * (4.25),

i.e. G is increasing exactly where (4.25) holds. `equilibria_at_mass` counts the roots by a
sign-change sweep on a fine grid refined with `optimistix.Bisection`; `fold_points` finds where
(4.25) = 0 and `cusp` the dead volume where the two folds meet (`optimistix.Newton`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .. import params as P
from ..characteristic import load_force_fl2
from ..models.m2 import M2

STABLE, MARGINAL, UNSTABLE = 0, 1, 2
CLASS_NAMES = ("stable", "marginal", "unstable")
P_SCALE = 1e5  # Pa, the root finder works on p / P_SCALE


def with_dead_volume(model: M2, V_d) -> M2:
    """``model`` with dead volume ``V_d`` [m^3] (works on tracers)."""
    return eqx.tree_at(lambda m: m.params, model, P.replace(model.params, V_d=V_d))


def fl2(model: M2, x):
    """Fl2(x) [N] of the model's characteristic (M1A7)."""
    p = model.params
    return load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x)


def fl2_slope(model: M2, x):
    """dFl2/dx [N/m] by autodiff."""
    return jax.grad(lambda xx: fl2(model, xx))(jnp.asarray(x, dtype=float))


def equilibrium_pressure(model: M2, x):
    """p*(x) [Pa]: the root of f2(p, v = 0, x) = 0 (3.20), by `optimistix.Newton`.

    (f2 is affine in p, so Newton converges in one step; the root finder keeps this valid for
    any characteristic or force law.) Returns (p*, root-finder result code).
    """
    x = jnp.asarray(x, dtype=float)

    def f2(q, _):
        return model.f(jnp.stack([q * P_SCALE, jnp.zeros_like(x), x]))[1]

    q0 = model.params.disturbances.p_amb / P_SCALE
    sol = optx.root_find(f2, optx.Newton(rtol=1e-13, atol=1e-12), q0, throw=False, max_steps=64)
    return sol.value * P_SCALE, sol.result._value


def criterion(model: M2, p, x):
    """The left side of (4.25), dFl2/dx + p A_pst^2 / V(x) [N/m] (with a2 = criterion / m_pst)."""
    pr = model.params
    V = pr.chamber.V_d + pr.piston.A_pst * x
    return fl2_slope(model, x) + p * pr.piston.A_pst**2 / V


def jacobian(model: M2, y):
    """d/dy of f(y) + g(y) sigma_v at sigma_v = 0 (valves closed), by ``jax.jacfwd``: (B.3)."""
    return jax.jacfwd(lambda yy: model.vector_field(0.0, yy, 0.0))(jnp.asarray(y, dtype=float))


def residual(model: M2, y):
    """max over the states of |dy/dt| / state_scale [1/s] at sigma_v = 0: zero at an equilibrium."""
    r = model.vector_field(0.0, jnp.asarray(y, dtype=float), 0.0) / jnp.asarray(model.state_scale)
    return jnp.max(jnp.abs(r))


def _classify_one(model: M2, x, marginal_rtol):
    p, code = equilibrium_pressure(model, x)
    y = jnp.stack([p, jnp.zeros_like(p), x])
    pr = model.params
    V = pr.chamber.V_d + pr.piston.A_pst * x
    slope = fl2_slope(model, x)
    term = p * pr.piston.A_pst**2 / V
    c = slope + term
    scale = jnp.abs(slope) + jnp.abs(term)
    cls = jnp.where(jnp.abs(c) <= marginal_rtol * scale, MARGINAL, jnp.where(c > 0, STABLE, UNSTABLE))
    ev = jnp.linalg.eigvals(jacobian(model, y))
    # Drop the structural zero eigenvalue (mass conservation): the one of smallest modulus. The
    # product of the other two is a2 of (4.18); it decides "marginal" on the same scale as (4.25).
    k0 = jnp.argmin(jnp.abs(ev))
    keep = jnp.arange(3) != k0
    re_max = jnp.max(jnp.where(keep, ev.real, -jnp.inf))
    a2_eig = jnp.prod(jnp.where(keep, ev, 1.0)).real
    cls_eig = jnp.where(jnp.abs(a2_eig) * pr.piston.m_pst <= marginal_rtol * scale, MARGINAL,
                        jnp.where(re_max < 0, STABLE, UNSTABLE))  # fmt: skip
    return dict(p=p, x=x, criterion=c, criterion_scale=scale, cls=cls, eigvals=ev, cls_eig=cls_eig, a2_eig=a2_eig,
                residual=residual(model, y), root_code=code, m_gas=p * V / (pr.constants.R * pr.disturbances.T_amb))  # fmt: skip


@eqx.filter_jit
def _classify_grid(model: M2, V_d, x, marginal_rtol):
    def one_vd(vd):
        m = with_dead_volume(model, vd)
        return jax.vmap(lambda xx: _classify_one(m, xx, marginal_rtol))(x)

    return jax.vmap(one_vd)(V_d)


def classify(model: M2, x, marginal_rtol: float = 1e-3) -> dict[str, np.ndarray]:
    """Equilibrium at stroke(s) ``x`` [m] and its class by (4.25) and by the eigenvalues."""
    x = np.atleast_1d(np.asarray(x, dtype=float))
    n = x.size
    xp = np.concatenate([x, np.repeat(x[-1:], _padded(n) - n)]) if n else np.zeros(_PAD)
    out = _classify_grid(model, jnp.atleast_1d(model.params.chamber.V_d), jnp.asarray(xp), jnp.asarray(marginal_rtol))
    return {k: np.asarray(v)[0][:n] for k, v in out.items()}


_PAD = 16


def _padded(n: int) -> int:
    """Array lengths are padded to a multiple of 16 so that few shapes are compiled."""
    return max(_PAD, -(-n // _PAD) * _PAD)


@dataclasses.dataclass(frozen=True)
class EquilibriumMap:
    """Equilibria over a (V_d, x) grid, arrays of shape (n_V, n_x) (eigvals: (n_V, n_x, 3)).

    Axes ``("V_d", "x_pst")`` with coordinates ``V_d`` [m^3], ``x`` [m]; ``p`` [Pa]; ``criterion``
    (4.25) [N/m]; ``cls`` / ``cls_eig`` in (stable, marginal, unstable) = (0, 1, 2);
    ``residual`` [1/s]; ``m_gas`` [kg].
    """

    V_d: np.ndarray
    x: np.ndarray
    p: np.ndarray
    criterion: np.ndarray
    cls: np.ndarray
    cls_eig: np.ndarray
    eigvals: np.ndarray
    residual: np.ndarray
    m_gas: np.ndarray
    root_code: np.ndarray
    a2_eig: np.ndarray

    def counts(self) -> dict[str, int]:
        return {n: int(np.sum(self.cls == k)) for k, n in enumerate(CLASS_NAMES)}

    def critical_dead_volume(self) -> float:
        """The smallest V_d of the grid with an unstable equilibrium (nan if none)."""
        rows = np.nonzero(np.any(self.cls == UNSTABLE, axis=1))[0]
        return float(self.V_d[rows[0]]) if rows.size else float("nan")

    def save(self, out: str | Path) -> list[Path]:
        """``out/equilibria.npz`` with the axes and every array above."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        npz = out / "equilibria.npz"
        np.savez(npz, axes=np.asarray(["V_d", "x_pst"]), V_d=self.V_d, x_pst=self.x, p_ch=self.p,
                 criterion=self.criterion, cls=self.cls, cls_eig=self.cls_eig, eigvals=self.eigvals,
                 residual=self.residual, m_gas=self.m_gas, class_names=np.asarray(CLASS_NAMES))  # fmt: skip
        return [npz]


def equilibrium_map(model: M2, V_d: Sequence[float], x: Sequence[float], marginal_rtol: float = 1e-3) -> EquilibriumMap:
    """Fig. 4.1: equilibria p*(x) over a grid of dead volume ``V_d`` [m^3] and stroke ``x`` [m]."""
    V_d = np.asarray(V_d, dtype=float)
    x = np.asarray(x, dtype=float)
    if np.any(V_d <= 0):
        raise ValueError(f"V_d must be > 0 m^3, got {V_d[V_d <= 0]}")
    rows = [classify(with_dead_volume(model, float(vd)), x, marginal_rtol) for vd in V_d]  # one executable
    out = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return EquilibriumMap(V_d=V_d, x=x, p=out["p"], criterion=out["criterion"], cls=out["cls"], cls_eig=out["cls_eig"],
                          eigvals=out["eigvals"], residual=out["residual"], m_gas=out["m_gas"], root_code=out["root_code"],
                          a2_eig=out["a2_eig"])  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Along a trajectory: fixed gas mass. The Section 6.3 question.
# ---------------------------------------------------------------------------------------------


def gas_mass_on_curve(model: M2, x):
    """m_gas(x) = p*(x) V(x) / (R T_amb) [kg]: the gas mass of the equilibrium at stroke x."""
    pr = model.params
    p = pr.disturbances.p_amb + fl2(model, x) / pr.piston.A_pst  # (3.20) with v = 0
    return p * (pr.chamber.V_d + pr.piston.A_pst * x) / (pr.constants.R * pr.disturbances.T_amb)


class CurveFunction(eqx.Module):
    """A scalar function of the stroke x along the equilibrium curve (one class, so that both
    kinds share their compiled grid evaluation and bisection):

    * ``kind = 0``: G(x) / m_gas = m_gas(x) / m_gas - 1 [-], zero at the equilibria with gas mass
      ``m_gas`` (`MassResidual`);
    * ``kind = 1``: (4.25) on the curve, dFl2/dx + p*(x) A^2 / V(x), in units of 1e4 N/m
      (`Criterion`).
    """

    model: M2
    m_gas: jax.Array
    kind: jax.Array

    def __call__(self, x):
        pr = self.model.params
        p = pr.disturbances.p_amb + fl2(self.model, x) / pr.piston.A_pst  # (3.20) with v = 0
        mass = p * (pr.chamber.V_d + pr.piston.A_pst * x) / (pr.constants.R * pr.disturbances.T_amb)
        return jnp.where(self.kind == 0, mass / self.m_gas - 1.0, criterion(self.model, p, x) / 1e4)


def MassResidual(model: M2, m_gas) -> CurveFunction:
    """G(x) / m_gas: zero at the equilibria with gas mass ``m_gas`` [kg]."""
    m_gas = jnp.asarray(m_gas, dtype=float)
    return CurveFunction(model, m_gas, jnp.zeros_like(m_gas))


def Criterion(model: M2) -> CurveFunction:
    """(4.25) along the equilibrium curve [1e4 N/m] (for a batched ``model``, batched too)."""
    shape = jnp.shape(model.params.chamber.V_d)
    return CurveFunction(model, jnp.ones(shape), jnp.ones(shape))


@eqx.filter_jit
def _on_grid(fn, xs):
    return jax.vmap(fn)(xs)


@eqx.filter_jit
def _bisect(fns, lo, hi):
    """Roots of ``fns[k]`` (a batched function module) in [lo[k], hi[k]], all at once."""
    # Bisection in mm: it stops when the bracket is below atol + rtol |x| *and* |fn| < atol.
    solver = optx.Bisection(rtol=1e-12, atol=1e-10)

    def one(fn, a, b):
        sol = optx.root_find(lambda u, _: fn(u * 1e-3), solver, 0.5e3 * (a + b),
                             options=dict(lower=a * 1e3, upper=b * 1e3), throw=False, max_steps=256)  # fmt: skip
        return sol.value * 1e-3, sol.result._value

    return jax.vmap(one)(fns, lo, hi)


def _brackets(vals: np.ndarray) -> np.ndarray:
    """Indices k with a sign change between vals[..., k] and vals[..., k+1]."""
    return np.sign(vals[..., :-1]) * np.sign(vals[..., 1:]) < 0


def _batched(tree, n: int):
    """Every array leaf of ``tree`` broadcast to a leading batch axis of length ``n``."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)) if eqx.is_array(a) else a, tree)


def _refine(fns, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Bisect brackets [lo[k], hi[k]] of ``fns`` (a function module whose every array leaf has a
    leading axis of length len(lo)), padded so that few shapes compile; nan where it failed."""
    n = lo.size
    if n == 0:
        return np.zeros(0)
    m = _padded(n)
    sel = np.concatenate([np.arange(n), np.zeros(m - n, dtype=int)])
    fb = jax.tree_util.tree_map(lambda a: a[sel] if eqx.is_array(a) else a, fns)
    r, codes = _bisect(fb, jnp.asarray(lo[sel]), jnp.asarray(hi[sel]))
    r, codes = np.asarray(r)[:n], np.asarray(codes)[:n]
    return np.where(codes == 0, r, np.nan)


def equilibria_at_masses(model: M2, m_gas: Sequence[float], x_range=(0.0, 0.02), n_grid: int = 4001,
                         marginal_rtol: float = 1e-3) -> list[dict[str, np.ndarray]]:  # fmt: skip
    """For each gas mass [kg] (a trajectory with closed valves), every equilibrium with x in
    ``x_range`` [m]: the roots of G(x) (module docstring), found by a sign-change sweep on
    ``n_grid`` points and refined by `optimistix.Bisection`, each classified (`classify`)."""
    m_gas = np.atleast_1d(np.asarray(m_gas, dtype=float))
    if np.any(~(m_gas > 0)):
        raise ValueError(f"m_gas must be > 0 kg, got {m_gas[~(m_gas > 0)]}")
    xs = np.linspace(*x_range, n_grid)
    curve = np.asarray(_on_grid(MassResidual(model, jnp.asarray(1.0)), jnp.asarray(xs))) + 1.0  # m_gas(x)
    vals = curve[None, :] / m_gas[:, None] - 1.0
    which, k = np.nonzero(_brackets(vals))
    fns = MassResidual(_batched(model, which.size), jnp.asarray(m_gas[which]))
    roots = _refine(fns, xs[k], xs[k + 1])
    exact_w, exact_k = np.nonzero(vals == 0)
    which = np.concatenate([which, exact_w])
    roots = np.concatenate([roots, xs[exact_k]])
    ok = np.isfinite(roots)
    which, roots = which[ok], roots[ok]
    c_all = classify(model, roots, marginal_rtol) if roots.size else None
    out = []
    for j, mg in enumerate(m_gas):
        sel = np.nonzero(which == j)[0]
        sel = sel[np.argsort(roots[sel])]
        if c_all is None or sel.size == 0:
            e = {"x": np.zeros(0), "p": np.zeros(0), "cls": np.zeros(0, int), "criterion": np.zeros(0),
                 "residual": np.zeros(0), "mass_error": np.zeros(0)}  # fmt: skip
        else:
            e = {key: np.asarray(v)[sel] for key, v in c_all.items()}
            e["mass_error"] = e["m_gas"] / mg - 1.0
        out.append(e)
    return out


def equilibria_at_mass(model: M2, m_gas: float, x_range=(0.0, 0.02), n_grid: int = 4001,
                       marginal_rtol: float = 1e-3) -> dict[str, np.ndarray]:  # fmt: skip
    """Every equilibrium with gas mass ``m_gas`` [kg], see `equilibria_at_masses`."""
    return equilibria_at_masses(model, [m_gas], x_range, n_grid, marginal_rtol)[0]


def fold_points(model: M2, x_range=(0.0, 0.02), n_grid: int = 4001) -> np.ndarray:
    """Strokes x [m] where (4.25) = 0 on the equilibrium curve: the saddle-node (fold) points."""
    xs = np.linspace(*x_range, n_grid)
    vals = np.asarray(_on_grid(Criterion(model), jnp.asarray(xs)))
    k = np.nonzero(_brackets(vals))[0]
    r = _refine(Criterion(_batched(model, k.size)), xs[k], xs[k + 1])
    return np.sort(r[np.isfinite(r)])


def cusp(model: M2, x0: float | None = None, V0: float | None = None) -> dict[str, float]:
    """The dead volume V_d,c [m^3] and stroke x_c [m] where the two folds meet:
    (4.25) = 0 and d(4.25)/dx = 0 on the equilibrium curve (`optimistix.Newton` on (x, V_d))."""

    def crit(z, _):
        xx, vd = z[0] * 1e-3, z[1] * 1e-3
        m = with_dead_volume(model, vd)

        def c(x1):
            p = m.params.disturbances.p_amb + fl2(m, x1) / m.params.piston.A_pst
            return criterion(m, p, x1) / 1e4

        return jnp.stack([c(xx), jax.grad(c)(xx) * 1e-3])

    if x0 is None:  # start at the steepest descent of the characteristic
        xs = jnp.linspace(0.0, 0.02, 2001)
        x0 = float(xs[jnp.argmin(jax.vmap(lambda xx: fl2_slope(model, xx))(xs))])
    if V0 is None:
        p = float(model.params.disturbances.p_amb + fl2(model, x0) / model.params.piston.A_pst)
        A = float(model.params.piston.A_pst)
        V0 = max(p * A**2 / max(-float(fl2_slope(model, x0)), 1.0) - A * x0, 1e-5)
    sol = optx.root_find(crit, optx.Newton(rtol=1e-12, atol=1e-12), jnp.asarray([x0 * 1e3, V0 * 1e3]), throw=False,
                         max_steps=100)  # fmt: skip
    z = np.asarray(sol.value) * 1e-3
    return {"x_c": float(z[0]), "V_d_c": float(z[1]), "result_code": int(sol.result._value),
            "m_gas_c": float(gas_mass_on_curve(with_dead_volume(model, z[1]), z[0]))}  # fmt: skip


def pitchfork_study(model: M2, V_d_values: Sequence[float], x_range=(0.0, 0.02), n_mass: int = 121,
                    n_grid: int = 4001, progress: bool = True) -> dict:  # fmt: skip
    """Count the equilibria along trajectories with closed valves (fixed gas mass) over a grid of
    gas masses for each dead volume; record the fold window where there are three."""
    iterator = list(V_d_values)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="equilibria per gas mass", unit="V_d")
    rows = []
    for vd in iterator:
        m = with_dead_volume(model, float(vd))
        xs = np.linspace(*x_range, n_grid)
        mc = np.asarray(_on_grid(MassResidual(m, jnp.asarray(1.0)), jnp.asarray(xs))) + 1.0
        folds = fold_points(m, x_range, n_grid)
        window = np.sort(np.asarray(jax.vmap(lambda xx: gas_mass_on_curve(m, xx))(jnp.asarray(folds)))) if folds.size else folds
        masses = np.linspace(mc.min() * 1.0001, mc.max() * 0.9999, n_mass)
        if window.size == 2:  # resolve the (narrow) fold window as well
            w = np.linspace(window[0], window[1], n_mass // 2 + 2)[1:-1]
            masses = np.sort(np.concatenate([masses, w, window * (1 - 1e-6), window * (1 + 1e-6)]))
        eqs = equilibria_at_masses(m, masses, x_range, n_grid)
        rows.append({"V_d": float(vd), "m_gas": masses, "count": np.asarray([e["x"].size for e in eqs]),
                     "n_unstable": np.asarray([int(np.sum(e["cls"] == UNSTABLE)) for e in eqs]),
                     "max_residual": float(max([np.max(e["residual"], initial=0.0) for e in eqs])),
                     "folds_x": folds, "fold_m_gas": window})  # fmt: skip
    return {"rows": rows, "cusp": cusp(model)}


# ---------------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------------

_COLORS = {STABLE: "k", MARGINAL: "tab:orange", UNSTABLE: "tab:red"}


def figure_4_1(emap: EquilibriumMap, path: str | Path, title: str = "") -> Path:
    """3-D scatter like Fig. 4.1: equilibria over (x_pst, p_ch) with V_d on the third axis, plus
    a (V_d, x_pst) class map."""
    from ..plots import pyplot, save

    plt = pyplot()
    fig = plt.figure(figsize=(13, 5.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    X = np.broadcast_to(emap.x[None, :], emap.p.shape)
    VD = np.broadcast_to(emap.V_d[:, None], emap.p.shape)
    for k, name in enumerate(CLASS_NAMES):
        sel = emap.cls == k
        if np.any(sel):
            ax.scatter(X[sel], emap.p[sel], VD[sel], s=6, c=_COLORS[k], label=name, depthshade=False)
    ax.set_xlabel("x_pst [m]")
    ax.set_ylabel("p_ch [Pa]")
    ax.set_zlabel("V_d [m^3]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("equilibria (v_pst = 0), cf. Fig. 4.1")
    ax2 = fig.add_subplot(1, 2, 2)
    from matplotlib.colors import ListedColormap

    ax2.pcolormesh(emap.x * 1e3, emap.V_d * 1e3, emap.cls, cmap=ListedColormap([_COLORS[k] for k in range(3)]),
                   vmin=-0.5, vmax=2.5, shading="nearest")  # fmt: skip
    ax2.contour(emap.x * 1e3, emap.V_d * 1e3, emap.criterion, levels=[0.0], colors="w", linewidths=1.0)
    ax2.axhline(5.5982e-1, color="tab:blue", lw=1, ls="--")
    ax2.text(emap.x[0] * 1e3 + 0.3, 5.5982e-1 + 0.05, "nominal V_d", color="tab:blue", fontsize=8)
    ax2.set_xlabel("x_pst [mm]")
    ax2.set_ylabel("V_d [dm^3]")
    ax2.set_title("class by (4.25): black stable, orange marginal, red unstable")
    return save(fig, path, suptitle=title)


def pitchfork_figure(model: M2, study: dict, path: str | Path, V_d_curves: Sequence[float], sims: list | None = None) -> Path:
    """Left: equilibrium stroke vs gas mass for several V_d (solid stable, dashed unstable).
    Middle: number of equilibria over (gas mass, V_d) with the fold lines and the cusp.
    Right (if ``sims``): closed-valve M2 runs started on both sides of an unstable equilibrium."""
    from ..plots import pyplot, save

    plt = pyplot()
    ncol = 3 if sims else 2
    fig, axes = plt.subplots(1, ncol, figsize=(5.6 * ncol, 4.6))
    ax = axes[0]
    xs = np.linspace(0.0, 0.02, 801)
    for vd in V_d_curves:
        m = with_dead_volume(model, float(vd))
        mg = np.asarray(jax.vmap(lambda xx: gas_mass_on_curve(m, xx))(jnp.asarray(xs)))
        c = classify(m, xs)
        stable = np.asarray(c["cls"]) != UNSTABLE
        (line,) = ax.plot(np.where(stable, mg, np.nan) * 1e3, xs * 1e3, lw=1.4, label=f"V_d = {vd * 1e3:.2f} dm^3")
        ax.plot(np.where(~stable, mg, np.nan) * 1e3, xs * 1e3, lw=1.4, ls="--", color=line.get_color())
    ax.set_xlabel("gas mass m_gas [g] (fixed along a closed-valve trajectory)")
    ax.set_ylabel("equilibrium stroke x* [mm]")
    ax.set_title("equilibria along trajectories (dashed: unstable)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    for row in study["rows"]:
        col = np.where(row["count"] >= 3, "tab:red", "k")
        ax.scatter(row["m_gas"] * 1e3, np.full(row["m_gas"].shape, row["V_d"] * 1e3), c=col, s=3)
        if row["fold_m_gas"].size:
            ax.plot(row["fold_m_gas"] * 1e3, np.full(row["fold_m_gas"].shape, row["V_d"] * 1e3), "o", mfc="none",
                    color="tab:orange", ms=4)  # fmt: skip
    cp = study["cusp"]
    ax.plot(cp["m_gas_c"] * 1e3, cp["V_d_c"] * 1e3, "*", color="tab:blue", ms=12, label="cusp")
    ax.set_xlabel("gas mass m_gas [g]")
    ax.set_ylabel("V_d [dm^3]")
    ax.set_title("number of equilibria: black 1, red 3; o folds")
    ax.legend(fontsize=8)
    if sims:
        ax = axes[2]
        for s in sims:
            ax.plot(s["t"], s["x_pst"] * 1e3, lw=1.2, label=s["label"])
        for xe in sims[0].get("x_eq", []):
            ax.axhline(xe * 1e3, color="0.6", lw=0.8, ls=":")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("x_pst [mm]")
        ax.set_title("M2, valves closed, from next to the unstable equilibrium")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return save(fig, path)
