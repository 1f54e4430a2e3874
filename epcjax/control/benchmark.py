"""Table 5.1: the controllers of Chapter 5 on the test sequences of Section 5.6.

Controllers (`CONTROLLERS`):

| name | plant | position control | mass-flow control | Ts | state |
|---|---|---|---|---|---|
| ``LQ``   | M2 | LQ servo (5.1)-(5.6)            | sigma_v directly            | 5 ms | true |
| ``Hinf`` | M2 | H-inf + exact linearisation     | sigma_v directly            | 5 ms | true |
| ``SMC``  | M2 | SMC u = -k sat(s/Phi)           | sigma_v directly            | 5 ms | true |
| ``SMC1`` | M0 | SMC                             | static decomposition        | 5 ms | true |
| ``SMC2`` | M0 | SMC                             | static decomposition        | 1 ms | true |
| ``SMC3`` | M0 | SMC                             | dynamic decomposition (PWM) | 5 ms | true |
| ``SMC4`` | M0 | SMC                             | dynamic decomposition (PWM) | 5 ms | high-gain observer, 2 % noise |
| ``SMCfull`` | M2 | SMC with u_eq (5.18)-(5.19)  | sigma_v directly            | 5 ms | true (extra) |
| ``SMC1m1`` | M1 | SMC                            | static decomposition        | 5 ms | true (extra) |
| ``SMC3m1`` | M1 | SMC                            | dynamic decomposition, ideal-valve table t_s/T = sigma_T/sigma_m | 5 ms | true (extra) |

"true" state: the plant's own x_pst, v_pst, dv_pst/dt and p_ch (Table 5.1's SIL tests feed the
controllers the model's states; the observer enters with SMC4, Section 5.6.2).

`run_controller` simulates one controller on both tests; `evaluate` computes the indices of
MODEL.md 7 plus actuations (R7) and air (R8); `table_json`/`table_markdown` lay them out like
Table 5.1 beside the thesis' numbers; `write_results` writes JSON, Markdown, NPZ and PNG.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import indices as I
from .sequences import get_test

CONTROLLERS = ("LQ", "Hinf", "SMC", "SMC1", "SMC2", "SMC3", "SMC4")
EXTRA = ("SMCfull", "SMC1m1", "SMC3m1")
PLANT = {"LQ": "m2", "Hinf": "m2", "SMC": "m2", "SMCfull": "m2", "SMC1": "m0", "SMC2": "m0", "SMC3": "m0", "SMC4": "m0",
         "SMC1m1": "m1", "SMC3m1": "m1"}  # fmt: skip
SAMPLE = {"SMC2": 1e-3}  # s; 5 ms otherwise (Section 5.6.1)
LOG_DT = 1e-3  # s: saved grid of the closed-loop logs (n_sub = Ts / LOG_DT, at least 1)
M0_RTOL = 1e-4  # solver tolerance of the M0 loops (docs/control.md: indices vs 1e-5)


def smc_params(name: str) -> dict:
    """SMC tuning per controller (docs/control.md, "SMC tuning")."""
    from .smc import SMC_DEFAULT, SMC_M0

    return dict(SMC_M0) if PLANT.get(name) in ("m0", "m1") else dict(SMC_DEFAULT)


def make_loop(name: str, plant_params=None, smc: dict | None = None, lq_Q=None, hinf=None, noise: float | None = None,
              rtol: float | None = None):  # fmt: skip
    """The `ClosedLoop` of controller ``name`` (see the module table), with MODEL.md's default
    plant parameters unless ``plant_params``; the controllers always use the nominal design
    model (the robustness sweep perturbs the plant only)."""
    from .. import make_model
    from ..solvers import SolverConfig
    from .loop import ClosedLoop, DirectMassFlow, TrueState
    from .massflow import DynamicDecomposition, StaticDecomposition, ideal_lut
    from .observer import HighGainObserver
    from .smc import SlidingMode

    if name not in PLANT:
        raise ValueError(f"controller must be one of {CONTROLLERS + EXTRA}, got {name!r}")
    plant = make_model(PLANT[name], params=plant_params)
    Ts = SAMPLE.get(name, 5e-3)
    n_sub = max(1, int(round(Ts / LOG_DT)))
    if name == "LQ":
        from .lq import LQ_Q_DEFAULT, LQServo

        ctrl = LQServo.design(Q=LQ_Q_DEFAULT if lq_Q is None else lq_Q)
    elif name == "Hinf":
        from .hinf import HInfController

        ctrl = HInfController.design(Ts=Ts) if hinf is None else hinf
    else:
        ctrl = SlidingMode(**(smc_params(name) if smc is None else smc), w_eq=1.0 if name == "SMCfull" else 0.0)
    if PLANT[name] == "m2":
        return ClosedLoop(plant=plant, controller=ctrl, allocator=DirectMassFlow(), Ts=Ts, n_sub=n_sub)
    if name in ("SMC1", "SMC2", "SMC1m1"):
        alloc = StaticDecomposition()
    else:  # M1's valves switch instantly: its characteristic is the ideal one
        alloc = DynamicDecomposition(lut=ideal_lut()) if PLANT[name] == "m1" else DynamicDecomposition()
    est = HighGainObserver.design(Ts=Ts) if name == "SMC4" else TrueState()
    nz = (0.02 if name == "SMC4" else 0.0) if noise is None else noise
    r = M0_RTOL if rtol is None else rtol
    cfg = SolverConfig(rtol=r, atol=r, dt0=1e-6, max_steps=16384)
    return ClosedLoop(plant=plant, controller=ctrl, allocator=alloc, estimator=est, Ts=Ts, noise=nz, n_sub=n_sub,
                      config=cfg)  # fmt: skip


def smc_baseline(plant_params=None, observer: bool = False, noise: float | None = None, rtol: float | None = None):
    """The SMC baseline on M0 for other modules (the environments, the RL benchmark): SMC3 (sliding mode +
    dynamic mass-flow decomposition, 5 ms, true state) or, ``observer=True``, SMC4 (high-gain
    observer, 2 % sensor noise unless ``noise``). A `ClosedLoop`; drive it with
    ``epcjax.control.loop.init_state`` / ``step`` / ``run`` / ``simulate``, or get its action
    for a state with ``epcjax.control.loop.control``."""
    return make_loop("SMC4" if observer else "SMC3", plant_params=plant_params, noise=noise, rtol=rtol)


def run_controller(name: str, tests=("step", "engagement"), quick: bool = False, progress: bool = True, key=None,
                   **kw) -> dict:  # fmt: skip
    """Simulate ``name`` on the tests; ``quick`` shortens them (step test to 4.5 s: one step up
    and down; engagement test to 3 s: the first jump). Returns {test: LoopResult}."""
    import jax

    from .loop import simulate

    loop = make_loop(name, **kw)
    out = {}
    for k, test in enumerate(tests):
        ref = get_test(test)
        t1 = (4.5 if test == "step" else 3.0) if quick else None
        sub = None if key is None else jax.random.fold_in(key, k)
        # quick: 100-interval chunks divide both shortened horizons (one compiled chunk)
        out[test] = simulate(loop, ref, t1=t1, key=sub, progress=progress, desc=f"{name} {test}",
                             max_chunk=100 if quick else 200)  # fmt: skip
    return out


def evaluate(results: dict) -> dict:
    """Indices (MODEL.md 7), spec pass, actuations (R7) and air (R8) from {test: LoopResult}.

    Returns the 18 `indices.INDEX_NAMES` (NaN for a test not in ``results``), ``chi`` (5.31),
    ``spec_pass`` ({index: bool}, all 18), the reported-only `indices.EPS2_EXTRA_NAMES` [%],
    ``actuations`` (+ ``actuations_per_test``), ``air_kg`` (+ ``air_kg_per_test``) and ``timing``."""
    step, eng = results.get("step"), results.get("engagement")
    nan = float("nan")
    ind = {n: nan for n in I.INDEX_NAMES + I.EPS2_EXTRA_NAMES}
    if step is not None:
        c = step.columns
        ind.update(I.step_indices(c["t"], c["x_pst"]))
        ind.update(I.eps2_columns("step", c["t"], c["x_ref"], c["x_pst"]))
    if eng is not None:
        c = eng.columns
        ind.update(I.engagement_indices(c["t"], c["x_pst"], c["x_ref"]))
        ind.update(I.eps2_columns("engagement", c["t"], c["x_ref"], c["x_pst"]))
    out = {n: ind[n] for n in I.INDEX_NAMES}
    out["chi"] = I.chi(out)
    out["spec_pass"] = I.spec_pass(out)
    out.update({n: ind[n] for n in I.EPS2_EXTRA_NAMES})  # reported only: not in spec_pass or chi
    act, air, walls = {}, {}, {}
    for t, r in results.items():
        iv, c = r.intervals, r.columns
        act[t] = I.actuations(iv["on"], iv["t_off"], r.Ts) if np.any(iv["on"]) else 0
        air[t] = I.air_mass(c["mass_sl"]) + I.air_mass(c["mass_bl"])
        walls[t] = {"wall_s": r.wall_s, "run_s": r.run_s, "first_chunk_s": r.first_chunk_s,
                    "solver_steps": r.total_steps, "failed_intervals": r.n_failed}  # fmt: skip
    out["actuations"] = int(sum(act.values()))
    out["actuations_per_test"] = act
    out["air_kg"] = float(sum(air.values()))
    out["air_kg_per_test"] = air
    out["timing"] = walls
    return out


def _fmt(v, name: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if name.startswith("s") and name[1:].isdigit():
        return f"{v:.1f}"
    if name.startswith("eps2") or name == "chi":
        return f"{v:.2f}"
    return f"{v:.3f}"


def table_markdown(evals: dict, title: str = "Table 5.1 reproduced") -> str:
    """Markdown like Table 5.1: per index the weight, the spec, each controller's value (ours,
    thesis) with pass/fail, then chi, actuations, air and the two other readings of (5.30)
    (`indices.EPS2_EXTRA_NAMES`, reported only)."""
    names = [c for c in CONTROLLERS + EXTRA if c in evals]
    head = "| Nr. | index | w | spec | " + " | ".join(f"{c} ours | {c} thesis" for c in names) + " | unit |"
    sep = "|" + "---|" * (4 + 2 * len(names) + 1)
    lines = [f"### {title}", "", head, sep]
    for k, n in enumerate(I.INDEX_NAMES, start=1):
        cells = []
        for c in names:
            v = evals[c].get(n)
            ok = evals[c]["spec_pass"][n]
            cells.append(f"{_fmt(v, n)} {'pass' if ok else 'FAIL'}")
            cells.append(_fmt(I.THESIS_TABLE.get(c, {}).get(n), n))
        lines.append(f"| {k} | {n} | {I.WEIGHTS[n]} | {I.SPEC[n]} | " + " | ".join(cells) + f" | {I.UNITS[n]} |")
    chis = []
    for c in names:
        chis += [_fmt(evals[c]["chi"], "chi"), _fmt(I.THESIS_TABLE.get(c, {}).get("chi"), "chi")]
    lines.append(f"| | chi (5.31) | | {I.chi(I.SPEC):.2f} | " + " | ".join(chis) + " | - |")
    acts = []
    for c in names:
        acts += [str(evals[c]["actuations"]) if PLANT[c] != "m2" else "n/a", ""]
    lines.append("| | actuations (R7) | | | " + " | ".join(acts) + " | - |")
    airs = []
    for c in names:
        airs += [f"{1e3 * evals[c]['air_kg']:.2f}", ""]
    lines.append("| | air (R8) | | | " + " | ".join(airs) + " | g |")
    for form, label in (("printed", "eps2 printed form (5.30), step / engagement"),
                        ("rms", "eps2 RMS over mean(x_ref), step / engagement")):
        cells = []
        for c in names:
            st, en = (evals[c].get(f"eps2_{form}_{t}", float("nan")) for t in ("step", "engagement"))
            cells += [f"{_fmt(st, 'eps2')} / {_fmt(en, 'eps2')}", ""]
        lines.append(f"| | {label} | | | " + " | ".join(cells) + " | % |")
    return "\n".join(lines) + "\n"


def summary_markdown(evals: dict) -> str:
    """One row per controller: spec entries met, the failing ones, chi (ours, thesis),
    actuations (R7), air (R8)."""
    names = [c for c in CONTROLLERS + EXTRA if c in evals]
    lines = ["| controller | plant | Ts [ms] | spec met (of 18) | failing entries | chi ours | chi thesis | "
             "actuations | air [g] |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in names:
        e = evals[c]
        sp = e["spec_pass"]
        fails = [k for k in I.INDEX_NAMES if not sp[k]]
        th = I.THESIS_TABLE.get(c, {}).get("chi")
        act = str(e["actuations"]) if PLANT[c] != "m2" else "n/a"
        lines.append(f"| {c} | {PLANT[c].upper()} | {1e3 * SAMPLE.get(c, 5e-3):g} | {sum(sp.values())} | "
                     f"{', '.join(fails) or '-'} | {_fmt(e['chi'], 'chi')} | {_fmt(th, 'chi')} | {act} | "
                     f"{1e3 * e['air_kg']:.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def table_json(evals: dict) -> dict:
    """``{controller: {index: value, ..., "chi", "spec_pass": {...}, <EPS2_EXTRA_NAMES>, "actuations",
    "air_kg", ...}}``; NaN as None."""
    out = {}
    for c, e in evals.items():
        d = {n: (None if not math.isfinite(e[n]) else e[n]) for n in I.INDEX_NAMES}
        d["chi"] = None if not math.isfinite(e["chi"]) else e["chi"]
        d.update({n: (None if not math.isfinite(e.get(n, math.nan)) else e[n]) for n in I.EPS2_EXTRA_NAMES})
        for k in ("spec_pass", "actuations", "actuations_per_test", "air_kg", "air_kg_per_test", "timing"):
            d[k] = e[k]
        d["plant"] = PLANT[c]
        d["Ts"] = SAMPLE.get(c, 5e-3)
        d["thesis"] = I.THESIS_TABLE.get(c)
        out[c] = d
    return out


def save_npz(path, result) -> Path:
    """``t`` [s], ``x_ref``, ``x_pst`` [m], ``p_ch`` [Pa], ``sigma_v`` (+ limits) [kg/s], valve
    commands ``md_*`` (0/1 on the saved grid) and per-interval on-times ``ts_*`` [s]."""
    c, iv = result.columns, result.intervals
    cols = {k: c[k] for k in ("t", "x_ref", "x_pst", "v_pst", "p_ch", "sigma_v", "sigma_raw", "sigma_min",
                               "sigma_max", "md_sl", "md_bl", "md_se", "md_be", "mass_sl", "mass_bl", "mass_se",
                               "mass_be")}  # fmt: skip
    extra = {"t_interval": iv["t"], "x_meas": iv["x_meas"], "z_est": iv["est"], "z_true": iv["true"], "s": iv["s"]}
    for j, v in enumerate(("sl", "bl", "se", "be")):
        extra[f"ts_{v}"] = iv["on"][:, j] * iv["t_off"][:, j]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, columns=np.asarray(list(cols)), Ts=result.Ts, **cols, **extra)
    return path


def write_results(out_dir, results_by_controller: dict, evals: dict, meta: dict | None = None) -> list[Path]:
    """Write ``table5_1.json``, ``table5_1.md``, ``<controller>-<test>.npz`` and the figures."""
    from ..io import write_json
    from .plots import control_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for c, res in results_by_controller.items():
        for t, r in res.items():
            if not isinstance(r, StoredResult):
                written.append(save_npz(out / f"{c}-{t}.npz", r))
    order = [c for c in CONTROLLERS + EXTRA if c in evals]
    evals = {c: evals[c] for c in order}
    js = table_json(evals)
    written.append(write_json(out / "table5_1.json", {"controllers": js, "spec": I.SPEC, "weights": I.WEIGHTS,
                                                        "thesis": I.THESIS_TABLE, "thesis_spec_chi": I.THESIS_SPEC_CHI,
                                                        "meta": meta or {}}))  # fmt: skip
    md = "### Summary\n\n" + summary_markdown(evals) + "\n" + table_markdown(evals)
    (out / "table5_1.md").write_text(md)
    written.append(out / "table5_1.md")
    groups = {"m2": [c for c in ("LQ", "Hinf", "SMC", "SMCfull") if c in results_by_controller],
              "m1": [c for c in ("SMC1m1", "SMC3m1") if c in results_by_controller],
              "m0": [c for c in ("SMC1", "SMC2", "SMC3") if c in results_by_controller],
              "bench": [c for c in ("SMC4",) if c in results_by_controller]}  # fmt: skip
    figs = {"m2": ("5.14", "5.15"), "m1": ("5.16", "5.17"), "m0": ("5.16", "5.17"), "bench": ("5.19", "5.20")}
    for g, names in groups.items():
        for k, test in enumerate(("step", "engagement")):
            sel = {c: results_by_controller[c][test] for c in names if test in results_by_controller[c]}
            if sel:
                written.append(control_figure(sel, out / f"fig{figs[g][k]}-{g}-{test}.png",
                                              title=f"{test} test on {g.upper() if g != 'bench' else 'M0 (bench stand-in)'}"
                                              f" (cf. Fig. {figs[g][k]})"))  # fmt: skip
    return written


class StoredResult:
    """A run read back from its NPZ (enough for the figures): ``columns`` and ``Ts``."""

    def __init__(self, path):
        d = np.load(path)
        self.columns = {k: d[k] for k in d["columns"]}
        self.Ts = float(d["Ts"])


def load_previous(out_dir, skip=()) -> tuple[dict, dict]:
    """Earlier results in ``out_dir`` (table5_1.json + NPZ) for the controllers not in ``skip``:
    ({controller: {test: StoredResult}}, {controller: evaluation}) - for ``--merge``."""
    import json

    out = Path(out_dir)
    path = out / "table5_1.json"
    if not path.exists():
        return {}, {}
    js = json.loads(path.read_text())["controllers"]
    results, evals = {}, {}
    for c, d in js.items():
        if c in skip:
            continue
        e = {n: (float("nan") if d.get(n) is None else d[n]) for n in I.INDEX_NAMES + ("chi",) + I.EPS2_EXTRA_NAMES}
        for k in ("spec_pass", "actuations", "actuations_per_test", "air_kg", "air_kg_per_test", "timing"):
            e[k] = d[k]
        evals[c] = e
        results[c] = {t: StoredResult(out / f"{c}-{t}.npz") for t in ("step", "engagement") if (out / f"{c}-{t}.npz").exists()}
    return results, evals


def run_table(controllers=CONTROLLERS, quick: bool = False, progress: bool = True, out_dir=None) -> tuple[dict, dict]:
    """Run and evaluate the controllers; write the outputs to ``out_dir`` if given."""
    results, evals = {}, {}
    for c in controllers:
        t0 = time.perf_counter()
        results[c] = run_controller(c, quick=quick, progress=progress)
        evals[c] = evaluate(results[c])
        evals[c]["timing"]["controller_wall_s"] = time.perf_counter() - t0
    if out_dir is not None:
        write_results(out_dir, results, evals, {"quick": quick})
    return results, evals
