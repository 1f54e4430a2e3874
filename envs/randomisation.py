"""What a reset draws: the episode's plant (domain randomisation, as a wrapper of a plant
sampler), its reference, its initial stroke and its length.

Plant samplers compose: ``sampler(key, params) -> Params`` with ``params`` the `EnvParams`;
``DomainRandomisation(NominalPlant())`` is the env's.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Int, PRNGKeyArray

from epcjax.control.base import X100
from epcjax.control.sequences import Reference, engagement_test, step_test
from epcjax.params import IC2_BOX, Params, replace

from . import references as refs
from .params import TS


class PlantSampler(eqx.Module):
    """Abstract: ``sampler(key, params) -> Params``, the plant parameters of an episode."""

    @abc.abstractmethod
    def __call__(self, key: PRNGKeyArray, params) -> Params:
        """The episode's plant parameters (pure)."""


class NominalPlant(PlantSampler):
    """``params.plant`` unchanged."""

    def __call__(self, key: PRNGKeyArray, params) -> Params:
        return params.plant


class DomainRandomisation(PlantSampler):
    """``inner``'s plant with V_d, Fl_scale (load scale) and mu_pst scaled by factors drawn
    uniformly from the relative boxes ``params.rel_box`` and the five IC2 disturbances drawn
    uniformly from `IC2_BOX`, each moved ``params.randomize`` of the way from ``inner``'s value
    (0: ``inner``'s plant exactly).

    ``key`` splits into the relative draw (3,) and the IC2 draw (5,); ``inner`` gets a key folded
    from it."""

    inner: PlantSampler

    def __call__(self, key: PRNGKeyArray, params) -> Params:
        k1, k2 = jax.random.split(key)
        nom = self.inner(jax.random.fold_in(key, 1), params)
        u = jax.random.uniform(k1, (3,))
        rel = params.rel_box[:, 0] + u * (params.rel_box[:, 1] - params.rel_box[:, 0])
        rel = 1.0 + params.randomize * (rel - 1.0)
        lo = jnp.array([b[0] for b in IC2_BOX.values()])
        hi = jnp.array([b[1] for b in IC2_BOX.values()])
        d_nom = nom.disturbances.as_vector()
        d = lo + jax.random.uniform(k2, (5,)) * (hi - lo)
        d = d_nom + params.randomize * (d - d_nom)
        vals = dict(V_d=nom.chamber.V_d * rel[0], Fl_scale=nom.load.scale * rel[1], mu_pst=nom.piston.mu_pst * rel[2])
        vals.update({name: d[j] for j, name in enumerate(IC2_BOX)})
        return replace(nom, **vals)


def episode_reference(key: PRNGKeyArray, params) -> Reference:
    """The reference of ``params.ref_mode``: 0 a draw of the random family over max_steps Ts
    (`envs.references.random_reference`), 1 the step test, 2 the engagement test, 3
    ``params.custom_ref``; selected leafwise (one shape, traceable mode)."""
    horizon = params.max_steps.astype(float) * TS
    rnd = refs.random_reference(key, horizon)
    mode = params.ref_mode
    cands = (rnd, step_test(), engagement_test(), params.custom_ref)
    out = cands[0]
    for j in range(1, 4):
        out = jax.tree_util.tree_map(lambda a, b, j=j: jnp.where(mode == j, b, a), out, cands[j])
    return out


def initial_stroke(key: PRNGKeyArray, ref: Reference, params):
    """The rest stroke of the episode [m]: x_ref(0), in the random family (ref_mode 0) offset by
    U(-1, 1) ``params.x0_jitter`` and clipped to [0, X100]."""
    x0 = ref.value(0.0)
    jit = params.x0_jitter * jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
    return jnp.where(params.ref_mode == 0, jnp.clip(x0 + jit, 0.0, X100), x0)


def episode_length(key: PRNGKeyArray, params) -> Int[Array, ""]:
    """The episode's horizon in intervals (int32): in the random family max_steps -
    U{0..length_jitter}, at least 1; else max_steps."""
    jl = jax.random.randint(key, (), 0, jnp.maximum(params.length_jitter, 0) + 1)
    horizon = jnp.where(params.ref_mode == 0, jnp.maximum(params.max_steps - jl, 1), params.max_steps)
    return horizon.astype(jnp.int32)
