"""Parameters as `equinox.Module` pytrees, with the defaults of MODEL.md (Table A.1 + choices).

Every numeric field is a float64 JAX array leaf, so any parameter can be differentiated
(``jax.grad``/``jacfwd``) or vmapped over. Constructors validate concrete values: a zero or
negative mass, area, volume, stiffness, resistance, turns count, temperature or pressure raises
``ValueError`` naming the field and the value. Disturbances outside the box IC2 warn
(`IC2Warning`); pass ``strict=True`` to `Disturbances.check_ic2` to raise instead.

Any parameter can be addressed by its MODEL.md symbol through `get`/`replace`/`names`
(``"A_pst"``, ``"V_d"``, ``"m_s"``, ``"U_sup"``, ...). Per-valve-size symbols carry the suffix
``_s`` (small valves sl, se) or ``_b`` (big valves bl, be); the symbols MODEL.md gives once for
all valves (``alpha``, ``R_mag``, ``c_v``, ``k_v``, ``k_cv``, ``x_lim1``) address both sizes
together (a single leaf for a gradient). The full table with units and provenance is
``docs/parameters.md``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .validation import check_nonnegative, check_positive, check_range
from .characteristic import CubicFl2, LoadCharacteristic, PchipTable
from .validation import as_float_array as _arr


def _f(default: float):
    return eqx.field(converter=_arr, default=default)


Scalar = Float[Array, "*batch"]


class Constants(eqx.Module):
    """Physical constants (Table A.1, confidence K).

    kappa: adiabatic exponent [-]; R: gas constant of air [J/(kg K)];
    mu0: vacuum permeability [V s/(A m)].
    """

    kappa: Scalar = _f(1.4)
    R: Scalar = _f(287.14)
    mu0: Scalar = _f(4e-7 * math.pi)

    def __check_init__(self):
        check_range("Constants", "kappa", self.kappa, 1.0, 5.0, lo_open=True)
        check_positive("Constants", "R", self.R, "J/(kg K)")
        check_positive("Constants", "mu0", self.mu0, "V s/(A m)")


class PowerStage(eqx.Module):
    """Low-side MOSFET power stage (2.43)-(2.44), Table 2.2 (Table A.1, PK).

    r_DS: drain-source on resistance [Ohm]; U_BR: avalanche breakdown voltage [V].
    """

    r_DS: Scalar = _f(0.071)
    U_BR: Scalar = _f(71.0)

    def __check_init__(self):
        check_positive("PowerStage", "r_DS", self.r_DS, "Ohm")
        check_positive("PowerStage", "U_BR", self.U_BR, "V")


class Valve(eqx.Module):
    """One solenoid magnet valve size (small: sl, se; big: bl, be), Table A.1 + MODEL.md.

    Attributes (units):
        d: orifice diameter [m]; d_arm: armature diameter [m];
        s: return spring stiffness [N/m]; x0: return spring pretension [m];
        m: armature mass [kg]; N: solenoid turns [-]; R: coil resistance [Ohm];
        alpha: contraction coefficient [-]; R_mag: constant part of the magnetic loop
        resistance [A/(V s)]; c_v: stroke-limit stiffness [N/m]; k_v: armature damping [N s/m];
        k_cv: contact damping at seat and stop [N s/m] (choice);
        x_lim1: seat [m]; x_lim2: full-open stop [m] (choice).
    """

    d: Scalar = eqx.field(converter=_arr)
    d_arm: Scalar = eqx.field(converter=_arr)
    s: Scalar = eqx.field(converter=_arr)
    x0: Scalar = eqx.field(converter=_arr)
    m: Scalar = eqx.field(converter=_arr)
    N: Scalar = eqx.field(converter=_arr)
    R: Scalar = eqx.field(converter=_arr)
    x_lim2: Scalar = eqx.field(converter=_arr)
    alpha: Scalar = _f(0.6)
    R_mag: Scalar = _f(1.2e7)
    c_v: Scalar = _f(1e7)
    k_v: Scalar = _f(30.0)
    k_cv: Scalar = _f(400.0)
    x_lim1: Scalar = _f(0.0)

    def __check_init__(self):
        self.check()

    def check(self, size: str = "") -> None:
        """Validate the concrete fields. ``size`` = ``"s"`` or ``"b"``: the valve's place in
        `Params` (small: sl, se; big: bl, be); the messages then name the MODEL.md symbol
        (``m_s``, ``R_b``; the shared ones ``alpha``, ``R_mag``, ``c_v``, ``k_v``, ``k_cv``,
        ``x_lim1`` without suffix) and the valve, as `replace` addresses them."""
        label = {"s": "small valve (sl, se)", "b": "big valve (bl, be)"}.get(size)
        n = "Valve" if label is None else f"Valve [{label}]"

        def sym(f):
            return f if label is None or f in _SHARED_VALVE else f"{f}_{size}"

        for f, u in (("d", "m"), ("d_arm", "m"), ("s", "N/m"), ("m", "kg"), ("N", "turns"),
                     ("R", "Ohm"), ("R_mag", "A/(V s)"), ("c_v", "N/m")):  # fmt: skip
            check_positive(n, sym(f), getattr(self, f), u)
        check_nonnegative(n, sym("x0"), self.x0, "m")
        check_nonnegative(n, sym("k_v"), self.k_v, "N s/m")
        check_nonnegative(n, sym("k_cv"), self.k_cv, "N s/m")
        check_range(n, sym("alpha"), self.alpha, 0.0, 1.0, lo_open=True)
        check_positive(n, f"{sym('x_lim2')} - {sym('x_lim1')}", self.x_lim2 - self.x_lim1, "m")

    @property
    def A_arm(self):
        """Armature cross-section pi d_arm^2 / 4 [m^2] (2.33)."""
        return math.pi * self.d_arm**2 / 4.0

    @property
    def A_port(self):
        """Orifice cross-section pi d^2 / 4 [m^2] (Table 2.4)."""
        return math.pi * self.d**2 / 4.0

    @property
    def A_eff(self):
        """Effective flow area alpha pi d^2 / 4 [m^2] of the ideal valve (M1A6)."""
        return self.alpha * self.A_port


def small_valve() -> Valve:
    """Small valve (sl, se), Table A.1; ``x_lim2`` = 0.8 mm is MODEL.md's choice."""
    return Valve(d=0.0015, d_arm=0.010, s=489.0, x0=0.0102, m=0.012, N=600.0, R=11.3, x_lim2=0.8e-3)


def big_valve() -> Valve:
    """Big valve (bl, be), Table A.1; ``x_lim2`` = 1.0 mm is MODEL.md's choice."""
    return Valve(d=0.0035, d_arm=0.012, s=567.0, x0=0.0063, m=0.016, N=910.0, R=9.1, x_lim2=1.0e-3)


class Chamber(eqx.Module):
    """Actuator chamber (2.23)-(2.27).

    V_d: dead volume [m^3] (A.1, PK); k_ht: heat transfer coefficient [W/(m^2 K)] (UK);
    A_ht: heat transfer area [m^2] (UK).
    """

    V_d: Scalar = _f(5.5982e-4)
    k_ht: Scalar = _f(8.25)
    A_ht: Scalar = _f(0.0689)

    def __check_init__(self):
        check_positive("Chamber", "V_d", self.V_d, "m^3")
        check_nonnegative("Chamber", "k_ht", self.k_ht, "W/(m^2 K)")
        check_positive("Chamber", "A_ht", self.A_ht, "m^2")


class Piston(eqx.Module):
    """Piston and lumped clutch mechanics (2.29)-(2.31), Tables 2.5-2.6.

    A_pst: piston area [m^2]; m_pst: lumped moving mass [kg]; mu_pst: friction coefficient [-];
    k_pst: damping [N s/m]; c_pst: stroke-limit stiffness [N/m];
    k_cpst: contact damping at the limits [N s/m] (choice);
    x_lim1_pst, x_lim2_pst: stroke limits [m] (choice);
    c_hsp: helper spring stiffness [N/m]; x_hsp0: helper spring pretension stroke [m];
    u_fr: steepness of M1's friction sigmoid [s/m] (choice).
    """

    A_pst: Scalar = _f(0.0227)
    m_pst: Scalar = _f(9.3922)
    mu_pst: Scalar = _f(0.1391)
    k_pst: Scalar = _f(2251.3825)
    c_pst: Scalar = _f(1e8)
    k_cpst: Scalar = _f(3e4)
    x_lim1_pst: Scalar = _f(-1.0e-3)
    x_lim2_pst: Scalar = _f(25.0e-3)
    c_hsp: Scalar = _f(1e4)
    x_hsp0: Scalar = _f(0.06)
    u_fr: Scalar = _f(1e4)

    def __check_init__(self):
        n = "Piston"
        for f, u in (("A_pst", "m^2"), ("m_pst", "kg"), ("k_pst", "N s/m"), ("c_pst", "N/m"),
                     ("c_hsp", "N/m"), ("u_fr", "s/m")):  # fmt: skip
            check_positive(n, f, getattr(self, f), u)
        check_nonnegative(n, "mu_pst", self.mu_pst)
        check_nonnegative(n, "k_cpst", self.k_cpst, "N s/m")
        check_nonnegative(n, "x_hsp0", self.x_hsp0, "m")
        check_positive(n, "x_lim2_pst - x_lim1_pst", self.x_lim2_pst - self.x_lim1_pst, "m")


# IC2 (Section 2.3): the thesis' disturbance box.
IC2_BOX: dict[str, tuple[float, float]] = {
    "U_sup": (16.0, 32.0),
    "p_sup": (7e5, 12e5),
    "T_sup": (233.0, 358.0),
    "p_amb": (0.92e5, 1.08e5),
    "T_amb": (233.0, 393.0),
}


class IC2Warning(UserWarning):
    """A disturbance lies outside the thesis' box IC2 (the model was not validated there)."""


class Disturbances(eqx.Module):
    """d = [U_sup, p_sup, T_sup, p_amb, T_amb] (2.47), nominal (2.74).

    U_sup: supply voltage [V]; p_sup: supply pressure [Pa]; T_sup: supply temperature [K];
    p_amb: ambient pressure [Pa]; T_amb: ambient temperature [K].
    Non-positive values raise; values outside IC2 warn with `IC2Warning`.
    """

    U_sup: Scalar = _f(24.0)
    p_sup: Scalar = _f(9.5e5)
    T_sup: Scalar = _f(293.0)
    p_amb: Scalar = _f(1e5)
    T_amb: Scalar = _f(293.0)

    def __check_init__(self):
        for f, u in (("U_sup", "V"), ("p_sup", "Pa"), ("T_sup", "K"), ("p_amb", "Pa"), ("T_amb", "K")):
            check_positive("Disturbances", f, getattr(self, f), u)
        self.check_ic2(strict=False)

    def check_ic2(self, strict: bool = False) -> None:
        """Warn (or with ``strict`` raise ``ValueError``) for entries outside the box IC2."""
        from .validation import is_concrete

        import numpy as np

        for f, (lo, hi) in IC2_BOX.items():
            v = getattr(self, f)
            if not is_concrete(v):
                continue
            v = np.asarray(v)
            if np.any(v < lo) or np.any(v > hi):
                msg = f"Disturbances.{f} = {v} lies outside IC2 [{lo}, {hi}]"
                if strict:
                    raise ValueError(msg)
                warnings.warn(msg, IC2Warning, stacklevel=4)

    def as_vector(self) -> Array:
        """[U_sup, p_sup, T_sup, p_amb, T_amb] (2.47)."""
        return jnp.stack([self.U_sup, self.p_sup, self.T_sup, self.p_amb, self.T_amb], axis=-1)


class Params(eqx.Module):
    """All parameters of the EPC plant: one pytree shared by M0, M1 and M2.

    Use `default_params` for MODEL.md's defaults; M1 and M2 default to the cubic Fl2.
    """

    constants: Constants = eqx.field(default_factory=Constants)
    power_stage: PowerStage = eqx.field(default_factory=PowerStage)
    small: Valve = eqx.field(default_factory=small_valve)
    big: Valve = eqx.field(default_factory=big_valve)
    chamber: Chamber = eqx.field(default_factory=Chamber)
    piston: Piston = eqx.field(default_factory=Piston)
    load: LoadCharacteristic = eqx.field(default_factory=PchipTable.default)
    disturbances: Disturbances = eqx.field(default_factory=Disturbances)

    def get(self, name: str):
        return get(self, name)

    def replace(self, **values) -> "Params":
        return replace(self, **values)


def default_params(model: str = "m0") -> Params:
    """MODEL.md defaults; ``model`` = ``"m0"`` (PCHIP Fl) or ``"m1"``/``"m2"`` (cubic Fl2)."""
    model = model.lower()
    if model == "m0":
        return Params()
    if model in ("m1", "m2"):
        return Params(load=CubicFl2())
    raise ValueError(f"model must be 'm0', 'm1' or 'm2', got {model!r}")


# ---------------------------------------------------------------------------------------------
# Addressing parameters by their MODEL.md symbol.
# ---------------------------------------------------------------------------------------------

_SHARED_VALVE = ("alpha", "R_mag", "c_v", "k_v", "k_cv", "x_lim1")
_PER_SIZE_VALVE = ("d", "d_arm", "s", "x0", "m", "N", "R", "x_lim2") + _SHARED_VALVE


def _registry() -> dict[str, tuple[Callable[[Params], Any], ...]]:
    reg: dict[str, tuple[Callable[[Params], Any], ...]] = {}
    for f in ("kappa", "R", "mu0"):
        reg[f] = ((lambda p, f=f: getattr(p.constants, f)),)
    for f in ("r_DS", "U_BR"):
        reg[f] = ((lambda p, f=f: getattr(p.power_stage, f)),)
    for f in _PER_SIZE_VALVE:
        reg[f"{f}_s"] = ((lambda p, f=f: getattr(p.small, f)),)
        reg[f"{f}_b"] = ((lambda p, f=f: getattr(p.big, f)),)
    for f in _SHARED_VALVE:
        reg[f] = ((lambda p, f=f: getattr(p.small, f)), (lambda p, f=f: getattr(p.big, f)))
    for f in ("V_d", "k_ht", "A_ht"):
        reg[f] = ((lambda p, f=f: getattr(p.chamber, f)),)
    for f in Piston.__dataclass_fields__:
        reg[f] = ((lambda p, f=f: getattr(p.piston, f)),)
    for f in IC2_BOX:
        reg[f] = ((lambda p, f=f: getattr(p.disturbances, f)),)
    reg["Fl_scale"] = ((lambda p: p.load.scale),)
    return reg


_REGISTRY = _registry()


# The unit of every parameter symbol of `names` (docs/parameters.md; "1": dimensionless), for
# labelled outputs (a sweep's coordinates).
UNITS: dict[str, str] = {
    "kappa": "1", "R": "J/(kg K)", "mu0": "V s/(A m)", "r_DS": "Ohm", "U_BR": "V",
    "d_s": "m", "d_b": "m", "d_arm_s": "m", "d_arm_b": "m", "s_s": "N/m", "s_b": "N/m", "x0_s": "m", "x0_b": "m",
    "m_s": "kg", "m_b": "kg", "N_s": "1", "N_b": "1", "R_s": "Ohm", "R_b": "Ohm", "x_lim2_s": "m", "x_lim2_b": "m",
    "alpha_s": "1", "alpha_b": "1", "R_mag_s": "A/(V s)", "R_mag_b": "A/(V s)", "c_v_s": "N/m", "c_v_b": "N/m",
    "k_v_s": "N s/m", "k_v_b": "N s/m", "k_cv_s": "N s/m", "k_cv_b": "N s/m", "x_lim1_s": "m", "x_lim1_b": "m",
    "alpha": "1", "R_mag": "A/(V s)", "c_v": "N/m", "k_v": "N s/m", "k_cv": "N s/m", "x_lim1": "m",
    "V_d": "m^3", "k_ht": "W/(m^2 K)", "A_ht": "m^2", "A_pst": "m^2", "m_pst": "kg", "mu_pst": "1",
    "k_pst": "N s/m", "c_pst": "N/m", "k_cpst": "N s/m", "x_lim1_pst": "m", "x_lim2_pst": "m", "c_hsp": "N/m",
    "x_hsp0": "m", "u_fr": "s/m", "Fl_scale": "1", "U_sup": "V", "p_sup": "Pa", "T_sup": "K", "p_amb": "Pa",
    "T_amb": "K",
}  # fmt: skip


def names() -> tuple[str, ...]:
    """Every addressable parameter symbol."""
    return tuple(_REGISTRY)


def _lookup(name: str):
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown parameter {name!r}; known: {', '.join(_REGISTRY)}") from None


def get(params: Params, name: str):
    """The value of parameter ``name`` (for a shared valve symbol: the small valve's value)."""
    return _lookup(name)[0](params)


def replace(params: Params, **values) -> Params:
    """A copy of ``params`` with the named parameters replaced (works on tracers: use it inside
    ``jax.grad``/``vmap`` to make parameters functions of ``lambda``). Shapes may differ from the
    defaults (e.g. a batch axis for vmapping)."""
    new = params
    for name, value in values.items():  # in order: a later name overrides an earlier alias
        paths = _lookup(name)
        v = jnp.asarray(value, dtype=float)
        new = eqx.tree_at(lambda p: [w(p) for w in paths], new, [v] * len(paths))
    _validate_concrete(new, values)
    return new


def _validate_concrete(params: Params, values: Mapping[str, Any]) -> None:
    """Re-run the field checks for a `replace` with concrete values (tree_at skips __init__)."""
    from .validation import is_concrete

    if not is_concrete(list(values.values())):
        return
    for module in (params.constants, params.power_stage, params.chamber, params.piston, params.disturbances):
        module.__check_init__()
    params.small.check("s")  # the messages name the symbol: m_s, not Valve.m
    params.big.check("b")
    if hasattr(params.load, "__check_init__"):
        params.load.__check_init__()
