"""How a solve ended: diffrax's `RESULTS` plus epcjax's own reasons, as one enumeration."""

from __future__ import annotations

import diffrax
from equinox._enum import EnumerationItem
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Int


class RESULTS(diffrax.RESULTS):
    """diffrax's results (``successful``, ``max_steps_reached``, ``dt_min_reached``,
    ``event_occurred``, ...) plus the reasons only epcjax's solves give. The integer codes of
    diffrax's items are diffrax's; epcjax's come after them."""

    nonfinite_state = "The state became non-finite (NaN or inf) on a fixed step, where no error test could reject it."
    max_phases_reached = "The hard-mode (hybrid) solve used its `max_phases` phases before reaching t1."


# equinox's enumerations keep an item's index in `_value` and have no public accessor for it (nor
# a constructor from an index); these two functions are the only place that reads it (equinox is
# capped in pyproject.toml). Integer codes are for files written to disk.
def result_code(result) -> Int[Array, "..."]:
    """The integer code of ``result`` (a `RESULTS` item, possibly batched)."""
    return RESULTS.promote(result)._value if result._enumeration is not RESULTS else result._value


def from_code(code: ArrayLike) -> RESULTS:
    """The `RESULTS` item with integer code ``code`` (any shape)."""
    return EnumerationItem(jnp.asarray(code, jnp.int32), RESULTS)


def message(result) -> str:
    """The message of a concrete, unbatched result (``"success"`` for success)."""
    return RESULTS[RESULTS.promote(result) if result._enumeration is not RESULTS else result] or "success"
