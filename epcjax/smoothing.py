"""The widths of the smooth switches, one per physical use (Tables 2.2-2.6).

A `Smoothing` is a pytree of widths in physical units. Its widths are leaves, so a width scan
(the convergence study) reuses one compiled solve; ``hard`` is static and selects the exact
``jnp.where`` branches of the tables (a separate compilation).

| field | unit | hybrid modes | default | what it smooths |
|---|---|---|---|---|
| ``md``    | -   | HM1-4 (Table 2.2) | 1e-3 | the test ``md > 0`` (band ``[0, w]``, so ``md = 0`` is exactly off) |
| ``i``     | A   | HM1-4 (Table 2.2) | 1e-3 | the test ``i > 0`` of the avalanche mode (band ``[0, w]``) |
| ``Pi``    | -   | HM5-6 (Table 2.3) | 1e-3 | ``Pi`` clipped to ``[Pi_crit, 1]`` (choked flow, no reverse flow A6) |
| ``x_v``   | m   | HM7-10 (Table 2.4) | 1e-6 | valve seat, ``d/4`` area limit and open stop |
| ``x_pst`` | m   | HM11 (Table 2.5) | 1e-5 | piston stroke limits |
| ``v_pst`` | m/s | HM12 (Table 2.6) | 1e-4 | Coulomb friction ``sign(v_pst)`` |

Hard mode and Coulomb friction: with the exact ``sign(v)`` the solution sticks (Filippov) while
the net force stays inside the friction band, and an adaptive solver chatters around ``v = 0``
(a narrow smoothed band does not help: Newton overshoots it, at 1e-5 m/s the solve stalls).
`epcjax.solve` therefore solves M0 in hard mode as a sequence of stick and slip phases with
diffrax events (`epcjax.stick_slip`): exact Table 2.6, no friction width at all. Every other
switch is exact in hard mode too.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .validation import check_positive


def _w(default: float):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=default)


class Smoothing(eqx.Module):
    """Widths of the smooth switches, in the physical unit of each switched variable."""

    md: jnp.ndarray = _w(1e-3)
    i: jnp.ndarray = _w(1e-3)
    Pi: jnp.ndarray = _w(1e-3)
    x_v: jnp.ndarray = _w(1e-6)
    x_pst: jnp.ndarray = _w(1e-5)
    v_pst: jnp.ndarray = _w(1e-4)
    hard: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        for name in ("md", "i", "Pi", "x_v", "x_pst", "v_pst"):
            check_positive(type(self).__name__, name, getattr(self, name))

    def w(self, name: str):
        """The width of switch ``name``, or ``None`` (exact branch) in hard mode."""
        return None if self.hard else getattr(self, name)

    def scaled(self, factor: float) -> "Smoothing":
        """All smooth widths multiplied by ``factor``."""
        return Smoothing(
            md=self.md * factor,
            i=self.i * factor,
            Pi=self.Pi * factor,
            x_v=self.x_v * factor,
            x_pst=self.x_pst * factor,
            v_pst=self.v_pst * factor,
            hard=self.hard,
        )


DEFAULT = Smoothing()
HARD = Smoothing(hard=True)


def parse_smoothing(spec: str | float | Smoothing | None) -> Smoothing:
    """``"default"``, ``"hard"``, a width scale (``"0.1"``) or a `Smoothing` -> `Smoothing`."""
    if spec is None:
        return DEFAULT
    if isinstance(spec, Smoothing):
        return spec
    if isinstance(spec, str):
        s = spec.strip().lower()
        if s == "default":
            return DEFAULT
        if s == "hard":
            return HARD
        try:
            factor = float(s)
        except ValueError:
            raise ValueError(
                f"smoothing must be 'hard', 'default' or a positive width scale, got {spec!r}"
            ) from None
    else:
        factor = float(spec)
    if not factor > 0:
        raise ValueError(f"smoothing width scale must be > 0, got {factor}")
    return DEFAULT.scaled(factor)
