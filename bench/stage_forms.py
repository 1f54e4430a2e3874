"""Unrolled against rolled Rosenbrock stages, run and differentiated, side by side.

    python bench/stage_forms.py [--rounds 7] [--t1 1.4]

`clutching` on M0 (1401 output points to t1), Rodas5P at rtol = atol 2e-6 (the tolerance matched to
CVODES at 1e-6, bench/batch_m0.py), the default checkpointed adjoint, with
``rolled_stages`` = ``False`` (unrolled), ``True`` (rolled) and ``None`` (the default: unrolled
when run, rolled when differentiated in reverse mode, `epcjax.solvers._fused`). For each: a
plain jitted solve of a scalar loss (the mean of x_pst^2) and ``jax.value_and_grad`` of it
for the six `peers.SENS_PARAMS`, every contender once per round; per-round ratios against the
unrolled stages, medians. Also: the first call of each (compile and one run, one process, no
persistent cache, so later entries may reuse nothing but JAX's in-process caches of other
programs), and the agreement of the values and gradients.

Target (the reason for the default): the default's plain solve compiles to the unrolled stages'
program (the instructions of XLA's optimised programs compared, names and source locations
stripped), so that it runs as fast, and its gradient is the rolled stages' bit for bit (a custom
VJP around the rolled loop's: the program differs in its bookkeeping, the arithmetic does not);
the timings show what that is worth.
Writes bench/results/stage_forms.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import re
import time

os.environ.setdefault("EPCJAX_COMPILE_CACHE", "0")  # first calls compile here, not load

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import epcjax  # noqa: E402
import peers  # noqa: E402
from _common import machine, write  # noqa: E402

FORMS = {"unrolled": False, "rolled": True, "default": None}


def functions(t1: float, tol: float) -> dict:
    """{(form, "plain" | "grad"): jitted function of the six parameters}."""
    model = epcjax.make_model("m0")
    setup = epcjax.get_scenario("clutching").setup("m0")
    x = model.state_names.index("x_pst")

    def loss(lam, rolled):
        p = epcjax.params.replace(model.params, **dict(zip(peers.SENS_PARAMS, lam)))
        cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(rolled_stages=rolled), rtol=tol, atol=tol)
        tr = epcjax.solve(eqx.tree_at(lambda m: m.params, model, p), setup.inputs, setup.y0, t1, n_save=1401,
                          config=cfg, throw=False)  # fmt: skip
        return jnp.mean((tr.y[:, x] / model.state_scale[x]) ** 2)

    fns = {}
    for form, rolled in FORMS.items():
        fns[form, "plain"] = jax.jit(lambda lam, r=rolled: loss(lam, r))
        fns[form, "grad"] = jax.jit(jax.value_and_grad(lambda lam, r=rolled: loss(lam, r)))
    return fns


def instructions(fn, *args) -> str:
    """The instructions of ``fn``'s optimised program (XLA's HLO), without names, source locations
    and stack frames: equal strings are the same compiled program."""
    text = fn.lower(*args).compile().as_text()
    text = re.sub(r", metadata=\{[^}]*\}|, stack_frame_id=\d+", "", text)
    text = re.sub(r"[\w.\-]+\.\d+", "X", text)
    return "\n".join(line for line in text.splitlines() if " = " in line and not re.match(r"^\s*\d+ ", line))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=11)
    ap.add_argument("--calls", type=int, default=5, help="plain solves per round (their median counts)")
    ap.add_argument("--t1", type=float, default=1.4)
    ap.add_argument("--tol", type=float, default=2e-6)
    args = ap.parse_args(argv)
    mach = machine()
    model = epcjax.make_model("m0")
    lam0 = jnp.asarray([float(epcjax.params.get(model.params, k)) for k in peers.SENS_PARAMS])
    fns = functions(args.t1, args.tol)
    first, out = {}, {}
    for key, fn in fns.items():
        t = time.perf_counter()
        out[key] = jax.block_until_ready(fn(lam0))
        first[key] = time.perf_counter() - t
        print(f"first call {key}: {first[key]:.1f} s", flush=True)
    walls = {key: [] for key in fns}
    for rnd in range(args.rounds):
        for key, fn in fns.items():
            calls = []
            for _ in range(args.calls if key[1] == "plain" else 1):
                t = time.perf_counter()
                jax.block_until_ready(fn(lam0))
                calls.append(time.perf_counter() - t)
            walls[key].append(float(np.median(calls)))
        print(f"round {rnd}: " + ", ".join(f"{k[0]} {k[1]} {v[-1]:.3f} s" for k, v in walls.items()), flush=True)
    med = {f"{k[0]}_{k[1]}": float(np.median(v)) for k, v in walls.items()}
    ratio = {f"{k[0]}_{k[1]}": float(np.median(np.asarray(v) / np.asarray(walls["unrolled", k[1]])))
             for k, v in walls.items()}  # fmt: skip
    g = {form: np.asarray(out[form, "grad"][1]) for form in FORMS}
    v = {form: float(out[form, "plain"]) for form in FORMS}
    agree = {
        "default_plain_equals_unrolled": v["default"] == v["unrolled"],
        "default_grad_equals_rolled": bool(np.array_equal(g["default"], g["rolled"])),
        "rolled_vs_unrolled_value_rel": abs(v["rolled"] - v["unrolled"]) / abs(v["unrolled"]),
        "rolled_vs_unrolled_grad_rel": float(np.max(np.abs(g["rolled"] - g["unrolled"]) / np.abs(g["unrolled"]))),
    }
    same = {"plain_is_unrolled": instructions(fns["default", "plain"], lam0) == instructions(fns["unrolled", "plain"], lam0),
            "grad_is_rolled": instructions(fns["default", "grad"], lam0) == instructions(fns["rolled", "grad"], lam0)}  # fmt: skip
    agree |= same
    target = same["plain_is_unrolled"] and agree["default_grad_equals_rolled"]
    payload = {"machine": mach, "t1": args.t1, "tol": args.tol, "rounds": args.rounds, "calls": args.calls, "walls": {f"{k[0]}_{k[1]}": w for k, w in walls.items()},
               "median_s": med, "ratio_vs_unrolled": ratio, "first_call_s": {f"{k[0]}_{k[1]}": t for k, t in first.items()},
               "agreement": agree, "target_met": bool(target)}  # fmt: skip
    rows = [f"| {form} (`rolled_stages={FORMS[form]}`) | {med[form + '_plain']:.3f} ({ratio[form + '_plain']:.2f}) | "
            f"{med[form + '_grad']:.3f} ({ratio[form + '_grad']:.2f}) | {first[form, 'plain']:.1f} / {first[form, 'grad']:.1f} |"
            for form in FORMS]  # fmt: skip
    table = "\n".join([
        f"# Rosenbrock stages unrolled and rolled, run and differentiated (bench/stage_forms.py)", "",
        f"{mach['cpu']}, {mach['cores']} cores (shared), load {mach['load_avg_1min']}, {mach['date']}. "
        f"`python bench/stage_forms.py`: `clutching` on M0 to {args.t1} s (1401 points), Rodas5P at {args.tol:g}, "
        f"default checkpointed adjoint; {args.rounds} rounds, each contender once per round; medians, and in "
        f"brackets the median of the per-round ratios to the unrolled stages (a plain solve: the median of "
        f"{args.calls} calls per round). First calls: compile and one run, "
        f"in this order in one process, no persistent cache.", "",
        "| stages | plain solve [s] | value_and_grad, 6 params [s] | first call: plain / grad [s] |",
        "|---|---|---|---|", *rows, "",
        f"The default's plain solve equals the unrolled one bit for bit: {agree['default_plain_equals_unrolled']}; "
        f"its gradient equals the rolled one's bit for bit: {agree['default_grad_equals_rolled']}. Rolled against "
        f"unrolled stages (rounding, and step sequences that part where a rounding tips an acceptance): value "
        f"{agree['rolled_vs_unrolled_value_rel']:.1e}, gradient {agree['rolled_vs_unrolled_grad_rel']:.1e} (relative).", "",
        f"The default's optimised programs (XLA's instructions, names and source locations stripped): the "
        f"unrolled stages' for the plain solve: {same['plain_is_unrolled']}; the rolled stages' for the gradient: "
        f"{same['grad_is_rolled']} (a custom VJP around the rolled loop's `jax.vjp`).", "",
        f"- the default compiles to the unrolled stages' program when run, and its gradient is the rolled "
        f"stages' bit for bit: {'met' if target else 'NOT met'}",
    ])  # fmt: skip
    write("stage_forms", payload, table)
    return payload


if __name__ == "__main__":
    main()
