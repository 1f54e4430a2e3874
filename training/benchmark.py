"""The policy benchmark: SMC3 and SMC4 vs the learned policies on the Section 5.6 tests on M0.

Every policy drives the same M0 env (``action="flow"``: the agent's sigma_v fraction goes
through the dynamic decomposition with the measured valve characteristics, Section 5.4.2; the
valve, power-stage and chamber dynamics run inside each 5 ms step; 1 ms output grid), on

* ``nominal``: MODEL.md's plant, no sensor noise (Table 5.1's setting), and
* ``randomized``: ``n_plants`` held-out plants (``randomize`` of the way into the boxes of
  V_d, Fl_scale, mu_pst and IC2; PRNG keys 90000+ never used in training) with sensor noise
  ``noise`` x Table 2.7 on the sensors: the learned policies' observations and SMC4's
  measurements (SMC3 reads the true state and runs noise-free; SMC4 is the same SMC behind the
  high-gain observer of Section 5.5, `training.baselines.ObserverSMCPolicy`);

and `epcjax.control.benchmark.evaluate` computes the Table 5.1 indices, chi (5.31), the valve
actuations (R7) and the air (R8). Results: ``policies.json``, ``policies.md`` and one PNG per
test with all policies.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import numpy as np

from epcjax.io import dumps

from .common import json_default
from .evaluate import ObsPolicy, evaluate_tests, summarize

HELD_OUT_SEED = 90_000


OBS_KEYS = ("n_preview", "preview_stride", "currents", "error_lowpass")  # the env keywords that shape the observation


def obs_kwargs(meta: dict) -> dict:
    """The observation keywords (`OBS_KEYS`) a checkpoint was trained with (``meta["env_kwargs"]``),
    so that it is evaluated on the observation it knows; {} for the defaults."""
    kw = meta.get("env_kwargs") or {}
    return {k: kw[k] for k in OBS_KEYS if k in kw}


def m0_env(n_sub: int = 5, integrator: str = "adaptive", **obs):
    """``(core, params)`` of the benchmark's M0 env: the ``"flow"`` action, ``n_sub`` output
    points per 5 ms interval and the plant step ``integrator``: by default the monolithic
    adaptive Rodas5P solve (the recorded results in bench/results/rl before the recipe were made
    with it), or ``"split"``, M0's registered default and 2-3x faster in a batch (the recipe's
    training, validation and benchmark); the two agree within the solver tolerance
    (docs/performance.md, "The split scheme in the env"). ``obs``: `OBS_KEYS` (the defaults
    otherwise)."""
    from envs.gym_env import build

    return build("m0", action="flow", n_sub=n_sub, integrator=integrator, **obs)


def load_policies(checkpoints: dict, core=None, params=None) -> dict:
    """``{name: (policy, meta)}`` from ``{name: checkpoint dir}`` (missing ones are skipped):
    an `ObsPolicy`, or for a residual checkpoint (``meta["residual"]``) the
    `training.residual.ResidualPolicy` on ``core`` (its SMC part needs the env). With ``core``,
    each checkpoint is checked (`check_checkpoint`) against ``core`` rebuilt with the
    checkpoint's observation keywords (`obs_kwargs`)."""
    from .policy import load
    from .residual import wrap

    out = {}
    for name, path in checkpoints.items():
        if path is None:
            continue
        pol, meta = load(path)
        if core is not None:
            check_checkpoint(name, path, pol, meta, core_for(core, meta))
        if meta.get("residual"):
            if core is None:
                raise ValueError(f"checkpoint {name!r} is a residual policy: load_policies needs the env core and params")
            out[name] = (wrap(core, params, pol, meta), meta)
        else:
            out[name] = (ObsPolicy(pol), meta)
    return out


def core_for(core, meta: dict):
    """``core`` with the observation fields of checkpoint ``meta`` (`obs_kwargs`)."""
    import dataclasses

    kw = obs_kwargs(meta)
    return dataclasses.replace(core, **kw) if kw else core


def check_checkpoint(name: str, path, policy, meta: dict, core) -> None:
    """Raise ValueError unless checkpoint ``name`` (at ``path``) can drive ``core``: the same
    observation size and an action coding with the same meaning (``"flow"``, or M2's
    ``"sigma"``, its flow fraction on M2)."""
    obs_dim = int(policy.obs_mean.shape[0])
    if meta.get("residual"):
        return  # the residual's MLP sees its own (reduced) observation; `training.residual.wrap` checks it
    if obs_dim != core.obs_dim:
        raise ValueError(f"checkpoint {name!r} at {str(path)!r} takes observations of size {obs_dim}, the env gives "
                         f"{core.obs_dim} ({core.model}, action {core.action.name!r}): trained on another env or "
                         "observation setting")  # fmt: skip
    action = (meta.get("env_kwargs") or {}).get("action")
    same = {core.action.name} | ({"sigma", "flow"} if core.action.name in ("sigma", "flow") else set())
    if action is not None and action not in same:
        raise ValueError(f"checkpoint {name!r} at {str(path)!r} was trained with the {action!r} action coding; this "
                         f"env drives {core.action.name!r}")  # fmt: skip


def pulse_name(name: str, fraction: float) -> str:
    """The benchmark's row name of policy ``name`` behind the sigma-delta modulator."""
    return f"{name} + pulses {fraction:g}"


def run_benchmark(checkpoints: dict, out_dir=None, n_plants: int = 4, randomize: float = 0.5,
                  noise: float | tuple[float, ...] = 0.1, t_max: float | None = None, include_smc: bool = True,
                  progress: bool = True, pulses: list[tuple[str, float]] = (), integrator: str = "adaptive",
                  plot_policies: tuple[str, ...] = ()) -> dict:  # fmt: skip
    """Evaluate SMC3, SMC4 (``include_smc``) and the checkpoints; returns the JSON-able results
    (and writes them).

    ``noise``: one factor (the setting ``randomized``) or several (one setting ``randomized,
    noise X`` each, on the same plants). ``integrator``: the M0 plant step (`m0_env`).
    ``pulses``: ``(name, fraction)`` pairs: policy ``name`` (SMC3 or a checkpoint's name) once
    more with the env's sigma-delta modulator (``EnvParams.pulse_fraction = fraction``), as the
    row `pulse_name` (name, fraction). ``plot_policies``: the policies of the Section 5.6
    figures (`plots_56`; default: every policy).
    """
    from .baselines import smc_observer_policy, smc_policy

    core, params = m0_env(integrator=integrator)
    policies = {}
    if include_smc:
        policies["SMC3"] = (smc_policy(core, params, name="SMC3"), {"algo": "smc", "privileged": "true state"})
        policies["SMC4"] = (smc_observer_policy(core, params, name="SMC4"),
                            {"algo": "smc", "privileged": "none (high-gain observer, measured x, p_ch, p_sup)"})
    policies.update(load_policies(checkpoints, core, params))
    for name, frac in pulses:
        if name not in policies:
            raise ValueError(f"pulses names policy {name!r}, which is not among {sorted(policies)}")
        if not 0.0 < float(frac) <= 1.0:
            raise ValueError(f"a pulse fraction must lie in (0, 1], got {frac} for {name!r}")
        pol, meta = policies[name]
        policies[pulse_name(name, frac)] = (pol, {**meta, "pulse_fraction": float(frac)})
    noises = (noise,) if np.ndim(noise) == 0 else tuple(noise)
    plants = jax.random.split(jax.random.PRNGKey(HELD_OUT_SEED), n_plants)
    settings = {"nominal": (params, jax.random.split(jax.random.PRNGKey(0), 1))}
    info = {"nominal": {"randomize": 0.0, "noise": 0.0, "members": 1}}
    for nz in noises:
        sname = "randomized" if len(noises) == 1 else f"randomized, noise {float(nz):g}"
        settings[sname] = (params.replace(randomize=randomize, noise=float(nz)), plants)
        info[sname] = {"randomize": randomize, "noise": float(nz), "members": n_plants}
    results = {"settings": info, "t_max": t_max, "integrator": integrator, "held_out_keys":
               f"split(PRNGKey({HELD_OUT_SEED}), {n_plants})", "policies": {}}  # fmt: skip
    logs = {}
    for name, (pol, meta) in policies.items():
        results["policies"][name] = {"meta": {k: v for k, v in meta.items() if k in ("algo", "env_id", "library", "residual",
                                                                                    "privileged", "model",
                                                                                    "pulse_fraction")}}  # fmt: skip
        for sname, (p, keys) in settings.items():
            p = p.replace(pulse_fraction=meta.get("pulse_fraction", 0.0))
            if meta.get("privileged") == "true state" and sname.startswith("randomized"):
                # the privileged full-state baseline (Table 5.1's setting) runs noise-free: its measured
                # p_ch, p_sup (flow limits, decomposition, modulator) are exact too
                p = p.replace(noise=0.0)
            t0 = time.perf_counter()
            ev = evaluate_tests(core_for(core, meta), p, pol, keys, t_max=t_max, progress=progress,
                                desc=f"{name} {sname}")  # fmt: skip
            wall = time.perf_counter() - t0
            results["policies"][name][sname] = {"summary": summarize(ev["members"]), "members": [_clean(m) for m in ev["members"]],
                                                "wall_s": wall}  # fmt: skip
            if sname == "nominal":
                logs[name] = ev["logs"]
    results["paired"] = paired(results)
    if out_dir is not None:
        write(results, logs, out_dir, plot_policies=plot_policies)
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


def write(results: dict, logs: dict, out_dir, plot_policies: tuple[str, ...] = ()) -> list[Path]:
    """Write ``policies.json`` (``results``), ``policies.md`` (`table_markdown` and
    `paired_markdown`), the `plots` and the `plots_56` of the nominal ``logs`` to ``out_dir``
    (created); returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policies.json").write_text(dumps(results, indent=2, default=json_default))
    md = table_markdown(results)
    if results.get("paired"):
        md += "\n" + paired_markdown(results["paired"])
    (out / "policies.md").write_text(md)
    written = [out / "policies.json", out / "policies.md"]
    written += plots(logs, out)
    written += plots_56(logs, out, tuple(plot_policies) or tuple(logs))
    return written


# The learned-policy target on the held-out plants (bench/, not a test): all 18 spec entries on at
# least 14 of 16 plants, chi >= 1.3 and above SMC3's in the paired mean by >= 3 standard errors,
# <= 70 % of SMC3's actuations and <= 110 % of its air.
TARGET = {"all_spec_fraction": 14 / 16, "chi": 1.3, "chi_gain_se": 3.0, "actuations_ratio": 0.7, "air_ratio": 1.1}


def paired(results: dict, baseline: str = "SMC3") -> dict:
    """Per setting with several members and per policy other than ``baseline``: the paired
    differences against ``baseline`` on the same plants and the target check (`TARGET`).

    ``chi_diff``: mean and standard error (std/sqrt(n), ddof 1) over the plants where both chi are
    defined (``n``); a policy with an undefined chi (an index never reached) counts 0 in
    ``chi_mean_nan0``. ``actuations_ratio``, ``air_ratio``: mean of the per-plant ratios.
    ``all_spec_plants``: plants on which every one of the 18 entries is met. ``target``: each
    criterion met (bool) and ``all``; None for the SMC baselines (meta ``algo == "smc"``: the
    target is for learned policies)."""
    from epcjax.control import indices as I

    pols = results["policies"]
    if baseline not in pols:
        return {}
    out = {}
    for sname, info in results["settings"].items():
        if info["members"] < 2:
            continue
        base = pols[baseline][sname]["members"]
        rows = {}
        for name, pr in pols.items():
            mem = pr[sname]["members"]
            chi = np.array([_num(m.get("chi")) for m in mem])
            chi_b = np.array([_num(m.get("chi")) for m in base])
            ok = np.isfinite(chi) & np.isfinite(chi_b)
            d = chi[ok] - chi_b[ok]
            se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
            act = np.array([m["actuations"] / max(b["actuations"], 1) for m, b in zip(mem, base)])
            air = np.array([m["air_kg"] / b["air_kg"] for m, b in zip(mem, base)])
            met = [spec_met(m) for m in mem]
            n_all = int(sum(all(x.values()) for x in met))
            chi0 = float(np.mean(np.where(np.isfinite(chi), chi, 0.0)))
            row = {"n": int(d.size), "chi_mean_nan0": chi0, "chi_defined": int(np.isfinite(chi).sum()),
                   "chi_diff_mean": float(np.mean(d)) if d.size else float("nan"), "chi_diff_se": se,
                   "actuations_ratio": float(np.mean(act)), "air_ratio": float(np.mean(air)),
                   "all_spec_plants": n_all, "members": len(mem),
                   "entries_failed": {n: int(sum(not x[n] for x in met)) for n in I.INDEX_NAMES}}
            gain_ok = d.size == len(mem) and np.isfinite(se) and row["chi_diff_mean"] >= TARGET["chi_gain_se"] * se
            row["target"] = {"all_spec": n_all >= TARGET["all_spec_fraction"] * len(mem) - 1e-9,
                             "chi": chi0 >= TARGET["chi"], "chi_gain": bool(gain_ok and row["chi_diff_mean"] > 0),
                             "actuations": row["actuations_ratio"] <= TARGET["actuations_ratio"],
                             "air": row["air_ratio"] <= TARGET["air_ratio"]}  # fmt: skip
            row["target"]["all"] = all(row["target"].values())
            if pr.get("meta", {}).get("algo") == "smc":
                row["target"] = None  # the target is for learned policies
            rows[name] = row
        out[sname] = rows
    return out


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def spec_met(member: dict) -> dict[str, bool]:
    """`epcjax.control.indices.spec_pass` of one evaluation result, from its values (None, as
    read back from JSON, fails like NaN)."""
    from epcjax.control import indices as I

    return I.spec_pass({n: _num(member.get(n)) for n in I.INDEX_NAMES})


def paired_markdown(pair: dict, baseline: str = "SMC3") -> str:
    """The `paired` results as one table per setting (a value that is None, as strict JSON writes
    NaN, shows as nan; the chi difference as "-" on no plant with both chis defined, without a
    standard error on one)."""
    lines = []
    for sname, rows in pair.items():
        lines += [f"### Paired against {baseline}: M0, {sname}", "",
                  "| policy | plants meeting all 18 | chi (undefined = 0) | chi minus SMC3's (n) | actuations / SMC3's | "
                  "air / SMC3's | entries failed (plants) | target |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, r in rows.items():
            failed = ", ".join(f"{n} {k}" for n, k in r["entries_failed"].items() if k) or "-"
            if r["target"] is None:
                tgt = "-"
            else:
                tgt = "met" if r["target"]["all"] else "not met (" + ", ".join(k for k, v in r["target"].items()
                                                                              if k != "all" and not v) + ")"  # fmt: skip
            v = {k: _num(r[k]) for k in ("chi_mean_nan0", "chi_diff_mean", "chi_diff_se", "actuations_ratio", "air_ratio")}
            lines.append(f"| {name} | {r['all_spec_plants']} of {r['members']} | {v['chi_mean_nan0']:.3f} | "
                         f"{_chi_diff(v['chi_diff_mean'], v['chi_diff_se'], r['n'])} | {v['actuations_ratio']:.2f} | "
                         f"{v['air_ratio']:.2f} | {failed} | {tgt} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def _chi_diff(mean: float, se: float, n: int) -> str:
    """The paired chi difference's cell: mean ± standard error (n plants)."""
    if n == 0:
        return "- (0)"
    return f"{mean:+.3f} ({n}, no standard error)" if n == 1 else f"{mean:+.3f} ± {se:.3f} ({n})"


def plots_56(logs: dict, out: Path, names: tuple[str, ...]) -> list[Path]:
    """The Section 5.6 figures (cf. Figs. 5.14-5.15), one PNG per test, ``out/section56-{test}.png``:
    per policy of ``names`` (one column each) x_ref and x_pst [% of X100], p_ch [bar] and the four
    valve commands (on-time per 5 ms interval, ms), member 0 of the nominal ``logs``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from epcjax.control.base import X100

    names = [n for n in names if n in logs]
    written = []
    for test in sorted({t for n in names for t in logs[n]}):
        fig, ax = plt.subplots(3, len(names), figsize=(4.2 * len(names), 7.5), sharex=True, squeeze=False)
        for j, name in enumerate(names):
            L = logs[name][test]
            t = L["t"][0]
            ax[0, j].plot(t, 100 * L["x_ref"][0] / X100, "k", lw=1.0, label="x_ref")
            ax[0, j].plot(t, 100 * L["x_pst"][0] / X100, "C0", lw=1.0, label="x_pst")
            ax[1, j].plot(t, L["p_ch"][0] / 1e5, "C3", lw=0.8)
            on = np.asarray(L["valves_on"][0], float) * np.asarray(L["t_off"][0], float) * 1e3
            for v, vname in enumerate(("sl", "bl", "se", "be")):
                ax[2, j].step(t, on[:, v] + 6 * v, where="post", lw=0.6, label=vname)
            ax[0, j].set_title(name, fontsize=9)
            ax[2, j].set_xlabel("t [s]")
        ax[0, 0].set_ylabel("stroke [% of X100]")
        ax[1, 0].set_ylabel("p_ch [bar]")
        ax[2, 0].set_ylabel("on-time [ms], offset 6 per valve")
        ax[0, 0].legend(fontsize=7)
        ax[2, 0].legend(fontsize=7, ncol=4)
        fig.suptitle(f"{test} test on the nominal M0 (Section 5.6)")
        written.append(_save(fig, out / f"section56-{test}.png"))
    return written


def _save(fig, path: Path) -> Path:
    """Lay out, write (90 dpi) and close a figure; returns ``path``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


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
        written.append(_save(fig, out / f"policies-{test}.png"))
    return written


