"""The policy benchmark: SMC3 vs the learned policies on the Section 5.6 tests on M0.

Every policy drives the same M0 env (``action="flow"``: the agent's sigma_v fraction goes
through the dynamic decomposition with the measured valve characteristics, Section 5.4.2; the
valve, power-stage and chamber dynamics run inside each 5 ms step; 1 ms output grid), on

* ``nominal``: MODEL.md's plant, no sensor noise (Table 5.1's setting), and
* ``randomized``: ``n_plants`` held-out plants (``randomize`` of the way into the boxes of
  V_d, Fl_scale, mu_pst and IC2; PRNG keys 90000+ never used in training) with sensor noise
  ``noise`` x Table 2.7 on the learned policies' observations (SMC3 reads the true state);

and `epcjax.control.benchmark.evaluate` computes the Table 5.1 indices, chi (5.31), the valve
actuations (R7) and the air (R8). Results: ``policies.json``, ``policies.md`` and one PNG per
test with all policies.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import numpy as np

from .common import json_default
from .evaluate import ObsPolicy, evaluate_tests, summarize

HELD_OUT_SEED = 90_000


def m0_env(n_sub: int = 5):
    """``(core, params)`` of the benchmark's M0 env: the ``"flow"`` action, ``n_sub`` output
    points per 5 ms interval and the monolithic adaptive Rodas5P solve (pinned rather than M0's
    registered default, the split scheme, so that the recorded results in bench/results/rl
    reproduce; the two agree within the solver tolerance: docs/performance.md, "The split scheme
    in the env")."""
    from envs.gym_env import build

    return build("m0", action="flow", n_sub=n_sub, integrator="adaptive")


def load_policies(checkpoints: dict, core=None, params=None) -> dict:
    """``{name: (policy, meta)}`` from ``{name: checkpoint dir}`` (missing ones are skipped):
    an `ObsPolicy`, or for a residual checkpoint (``meta["residual"]``) the
    `training.residual.ResidualPolicy` on ``core`` (its SMC part needs the env)."""
    from .policy import load
    from .residual import wrap

    out = {}
    for name, path in checkpoints.items():
        if path is None:
            continue
        pol, meta = load(path)
        if meta.get("residual"):
            if core is None:
                raise ValueError(f"checkpoint {name!r} is a residual policy: load_policies needs the env core and params")
            out[name] = (wrap(core, params, pol, meta), meta)
        else:
            out[name] = (ObsPolicy(pol), meta)
    return out


def pulse_name(name: str, fraction: float) -> str:
    """The benchmark's row name of policy ``name`` behind the sigma-delta modulator."""
    return f"{name} + pulses {fraction:g}"


def run_benchmark(checkpoints: dict, out_dir=None, n_plants: int = 4, randomize: float = 0.5, noise: float = 0.1,
                  t_max: float | None = None, include_smc: bool = True, progress: bool = True,
                  pulses: list[tuple[str, float]] = ()) -> dict:  # fmt: skip
    """Evaluate SMC3 and the checkpoints; returns the JSON-able results (and writes them).

    ``pulses``: ``(name, fraction)`` pairs: policy ``name`` (SMC3 or a checkpoint's name) once
    more with the env's sigma-delta modulator (``EnvParams.pulse_fraction = fraction``), as the
    row `pulse_name` (name, fraction).
    """
    from .baselines import smc_policy

    core, params = m0_env()
    policies = {}
    if include_smc:
        policies["SMC3"] = (smc_policy(core, params, name="SMC3"), {"algo": "smc", "privileged": "true state"})
    policies.update(load_policies(checkpoints, core, params))
    for name, frac in pulses:
        if name not in policies:
            raise ValueError(f"pulses names policy {name!r}, which is not among {sorted(policies)}")
        if not 0.0 < float(frac) <= 1.0:
            raise ValueError(f"a pulse fraction must lie in (0, 1], got {frac} for {name!r}")
        pol, meta = policies[name]
        policies[pulse_name(name, frac)] = (pol, {**meta, "pulse_fraction": float(frac)})
    settings = {
        "nominal": (params, jax.random.split(jax.random.PRNGKey(0), 1)),
        "randomized": (params.replace(randomize=randomize, noise=noise),
                       jax.random.split(jax.random.PRNGKey(HELD_OUT_SEED), n_plants)),
    }  # fmt: skip
    results = {"settings": {"nominal": {"randomize": 0.0, "noise": 0.0, "members": 1},
                            "randomized": {"randomize": randomize, "noise": noise, "members": n_plants}},
               "t_max": t_max, "policies": {}}  # fmt: skip
    logs = {}
    for name, (pol, meta) in policies.items():
        results["policies"][name] = {"meta": {k: v for k, v in meta.items() if k in ("algo", "env_id", "library", "residual",
                                                                                    "privileged", "model",
                                                                                    "pulse_fraction")}}  # fmt: skip
        for sname, (p, keys) in settings.items():
            p = p.replace(pulse_fraction=meta.get("pulse_fraction", 0.0))
            if meta.get("algo") == "smc" and sname == "randomized":
                # the privileged full-state baseline (Table 5.1's setting) runs noise-free: its measured
                # p_ch, p_sup (flow limits, decomposition, modulator) are exact too
                p = p.replace(noise=0.0)
            t0 = time.perf_counter()
            ev = evaluate_tests(core, p, pol, keys, t_max=t_max, progress=progress, desc=f"{name} {sname}")
            wall = time.perf_counter() - t0
            results["policies"][name][sname] = {"summary": summarize(ev["members"]), "members": [_clean(m) for m in ev["members"]],
                                                "wall_s": wall}  # fmt: skip
            if sname == "nominal":
                logs[name] = ev["logs"]
    if out_dir is not None:
        write(results, logs, out_dir)
    return results


def _clean(m: dict) -> dict:
    """An `evaluate` member as JSON: non-finite floats as None, without its timing."""
    out = {}
    for k, v in m.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif k != "timing":
            out[k] = v
    return out


def table_markdown(results: dict) -> str:
    """Per setting: each index (mean +/- std over members) per policy, the spec, pass marks."""
    from epcjax.control import indices as I

    names = list(results["policies"])
    lines = []
    for sname, info in results["settings"].items():
        lines += [f"### M0, {sname} ({info['members']} member(s), randomize {info['randomize']}, noise {info['noise']})", "",
                  "| index | spec | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]  # fmt: skip
        for n in list(I.INDEX_NAMES) + ["chi", "actuations", "air_kg"]:
            cells = []
            for c in names:
                s = results["policies"][c].get(sname, {}).get("summary", {})
                v = s.get(n, {})
                mean, std = v.get("mean"), v.get("std")
                if mean is None:
                    cells.append("-")
                    continue
                scale = 1e3 if n == "air_kg" else 1.0
                txt = f"{scale * mean:.3g}" + (f" ± {scale * std:.2g}" if info["members"] > 1 else "")
                if n in I.SPEC:
                    frac = s["spec_pass_fraction"][n]
                    txt += " ✓" if frac == 1.0 else (" ✗" if frac == 0.0 else f" ({100 * frac:.0f}%)")
                cells.append(txt)
            label = {"air_kg": "air [g]", "chi": "chi (5.31)", "actuations": "actuations (R7)"}.get(n, n)
            spec = I.SPEC.get(n, "")
            lines.append(f"| {label} | {spec} | " + " | ".join(cells) + " |")
        lines.append("| all spec entries met | | " + " | ".join(
            f"{100 * results['policies'][c][sname]['summary']['all_spec_fraction']:.0f}%" for c in names) + " |")
        lines.append("| all but the two eps2 | | " + " | ".join(
            f"{100 * results['policies'][c][sname]['summary']['all_spec_but_eps2_fraction']:.0f}%" for c in names) + " |")
        lines.append("")
    return "\n".join(lines)


def write(results: dict, logs: dict, out_dir) -> list[Path]:
    """Write ``policies.json`` (``results``), ``policies.md`` (`table_markdown`) and the `plots`
    of the nominal ``logs`` to ``out_dir`` (created); returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policies.json").write_text(json.dumps(results, indent=2, default=json_default))
    (out / "policies.md").write_text(table_markdown(results))
    written = [out / "policies.json", out / "policies.md"]
    written += plots(logs, out)
    return written


def plots(logs: dict, out: Path) -> list[Path]:
    """One PNG per test, ``out/policies-{test}.png``: x_ref and every policy's x_pst [% of
    X100], the tracking error [%] and the cumulative actuations over t [s], member 0 of each
    ``logs[name][test]`` (`training.evaluate.rollout` logs); returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from epcjax.control.base import X100

    written = []
    tests = sorted({t for lg in logs.values() for t in lg})
    for test in tests:
        fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        first = True
        for name, lg in logs.items():
            if test not in lg:
                continue
            L = lg[test]
            t = L["t"][0]
            if first:
                ax[0].plot(t, 100 * L["x_ref"][0] / X100, "k", lw=1.2, label="x_ref")
                first = False
            ax[0].plot(t, 100 * L["x_pst"][0] / X100, lw=1.0, label=name)
            ax[1].plot(t, 100 * (L["x_ref"][0] - L["x_pst"][0]) / X100, lw=0.8, label=name)
            ax[2].plot(t, np.cumsum(L["actuations"][0]), lw=1.0, label=name)
        ax[1].axhline(3, color="k", ls="--", lw=0.6)
        ax[1].axhline(-3, color="k", ls="--", lw=0.6)
        ax[1].set_ylim(-20, 20)
        ax[0].set_ylabel("x_pst [%]")
        ax[1].set_ylabel("x_ref - x_pst [%]")
        ax[2].set_ylabel("cumulative actuations")
        ax[2].set_xlabel("t [s]")
        ax[0].legend(fontsize=8)
        fig.suptitle(f"{test} test on M0 (nominal)")
        fig.tight_layout()
        p = out / f"policies-{test}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written


