"""Low-side MOSFET power stage: terminal voltage of a coil, (2.43)-(2.44), Table 2.2."""

from __future__ import annotations

import jax.numpy as jnp

from ..params import PowerStage
from ..smoothing import Smoothing
from ..switches import step


def terminal_voltage(md, i, U_sup, stage: PowerStage, sm: Smoothing, released=False):
    """Coil terminal voltage u_term = U_sup - u_pws [V] (2.43).

    Args:
        md: PWM duty cycle [-] in [0, 1]; i: coil current [A]; U_sup: supply voltage [V].
        released: the current has already reached 0 since the last switch-off (HM3 held
            exactly; used by the hard-mode event solver `epcjax.solvers._hybrid`, ignored when smooth).

    Table 2.2: HM1 (md > 0): u_term = md U_sup - r_DS i; HM2 (md = 0, i > 0, avalanche):
    u_term = U_sup - U_BR (about -47 V at 24 V); HM3 (md = 0, i = 0): u_term = 0.
    Both tests use bands above zero (``edge="above"``), so md = 0 and i = 0 are exact.
    """
    on = step(md, sm.w("md"), edge="above")  # HM1 vs HM2/HM3
    conducting = step(i, sm.w("i"), edge="above")  # HM2 vs HM3
    if sm.hard:
        conducting = conducting * (1.0 - jnp.asarray(released, dtype=conducting.dtype))
    u_on = md * U_sup - stage.r_DS * i  # (2.44) HM1
    u_avalanche = U_sup - stage.U_BR  # (2.44) HM2
    return on * u_on + (1.0 - on) * conducting * u_avalanche  # HM3 contributes 0
