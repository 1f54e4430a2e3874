"""Gradient-free training of the SMC3 residual on the M1 PWM env (OpenAI-ES, evosax), then its
evaluation on M0 like `epcjax evaluate` (an experiment, results in docs/rl.md).

    pip install -e ".[rl]"       # evosax is in the rl extra
    python bench/es_residual.py [--generations 60] [--population 32] [--sigma 0.05]
                                [--out bench/results/rl/es-m1pwm-gain-gate]

Why ES: the M1 PWM env has SMC3's hold chatter and ramp pulses (3,895 actuations; M0: 3,625)
that the smooth training plants lack, but BPTT through its on/off pulses makes the residual
worse at every evaluation (docs/rl.md); ES needs only the env's return, R7's discrete
actuation count included. Fitness: the mean return of ``--episodes`` episodes of 300 steps
(common random numbers within a generation; evosax minimises, so it gets -return); the mean of
the search distribution is evaluated every 5 generations on 16 fixed episodes and the best is
kept. The policy is `training.residual` in mode ``--mode`` (default gain-gate) with a 16x16 MLP
(a few hundred weights: ES scales badly with the dimension). Writes ``es.json`` (log),
``best/`` (a checkpoint `epcjax evaluate` and `benchmark-policies --extra` read) and
``best/eval/`` (the M0 evaluation). Wall time on the shared 2-core CPU: 805 s for the recorded
60 generations at population 32 and 8 episodes (11-17 s each), ~90 s for the M0 evaluation.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import epcjax  # noqa: E402,F401  (float64)
from epcjax.io import dumps  # noqa: E402
from envs.gym_env import build  # noqa: E402
from training import evaluate  # noqa: E402
from training import residual as R  # noqa: E402
from training.policy import MLPPolicy, partition_weights, save  # noqa: E402

ENV = dict(action="flow", pwm=True, length_jitter=100, x0_jitter=1e-3)
N_STEPS = 300


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generations", type=int, default=60)
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--sigma", type=float, default=0.05, help="search std in weight units (default 0.05)")
    ap.add_argument("--lr", type=float, default=3e-3, help="Adam step on the ES gradient (default 3e-3)")
    ap.add_argument("--mode", default="gain-gate", choices=R.MODES)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench/results/rl/es-m1pwm-gain-gate")
    args = ap.parse_args(argv)
    try:
        from evosax.algorithms import Open_ES
    except ImportError as err:
        raise SystemExit(f"bench/es_residual.py needs evosax (pip install -e '.[rl]'): {err}") from None

    core, params = build("m1", episode_steps=N_STEPS, **ENV)
    mlp = MLPPolicy.init(jax.random.PRNGKey(0), core.obs_dim, R.N_OUTPUTS[args.mode], hidden=(16, 16), squash="tanh")
    policy = R.make(core, params, R.zero_output(mlp), base="SMC3", scale=0.3, mode=args.mode, preview_keep=2)
    tp0, static = partition_weights(policy, lambda p: p.mlp)

    def episode_return(tp, key):
        return evaluate.episode_return(core, params, eqx.combine(tp, static), key, N_STEPS)

    returns = jax.jit(lambda tp, keys: jax.vmap(lambda k: episode_return(tp, k))(keys))
    fitness = jax.jit(lambda X, keys: jax.vmap(lambda tp: jnp.mean(returns(tp, keys)))(X))
    es = Open_ES(population_size=args.population, solution=tp0, optimizer=optax.adam(args.lr),
                 std_schedule=optax.constant_schedule(args.sigma))  # fmt: skip
    ep = es.default_params
    key = jax.random.PRNGKey(args.seed)
    state = es.init(key, tp0, ep)
    ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    eval_keys = jax.random.split(jax.random.PRNGKey(10_000), 16)
    start = time.perf_counter()
    base = float(jnp.mean(returns(tp0, eval_keys)))
    best, best_tp, best_gen = base, tp0, 0
    log = [dict(generation=0, eval_return=base, wall_s=time.perf_counter() - start)]
    print(f"SMC3 (zero correction): eval return {base:.2f}", flush=True)
    from tqdm.auto import tqdm

    for g in tqdm(range(1, args.generations + 1), desc="ES", unit="gen"):
        key, ka, kt, ke = jax.random.split(key, 4)
        X, state = ask(ka, state, ep)
        f = fitness(X, jax.random.split(ke, args.episodes))
        state, _ = tell(kt, X, -f, state, ep)
        if g % 5 == 0 or g == args.generations:
            mean_tp = es.get_mean(state)
            ev = float(jnp.mean(returns(mean_tp, eval_keys)))
            if ev > best:
                best, best_tp, best_gen = ev, mean_tp, g
            log.append(dict(generation=g, pop_mean=float(jnp.mean(f)), pop_max=float(jnp.max(f)), eval_return=ev,
                            wall_s=time.perf_counter() - start))  # fmt: skip
            tqdm.write(json.dumps(log[-1]))
    out = Path(args.out)
    meta = dict(algo="es", model="m1", env_id="epcjax/ClutchM1-v0", env_kwargs=ENV, residual="SMC3", residual_scale=0.3,
                residual_mode=args.mode, w_residual=0.0, residual_causal=False, residual_preview_keep=2,
                privileged="true state (SMC part)", generations=args.generations, population=args.population,
                episodes=args.episodes, sigma=args.sigma, lr=args.lr, seed=args.seed, best_generation=best_gen)  # fmt: skip
    save(eqx.combine(best_tp, static).mlp, out / "best", dict(meta, best_return=best))
    (out / "es.json").write_text(dumps(dict(meta=meta, base_return=base, best_return=best, log=log), indent=1))
    print(f"best eval return {best:.2f} (generation {best_gen}; SMC3 {base:.2f}); evaluating on M0", flush=True)
    subprocess.run([sys.executable, "-m", "epcjax.cli", "evaluate", str(out / "best"), "--model", "m0", "--no-progress"], check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
