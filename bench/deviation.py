"""Benchmark: how far M1 and M2 are from M0 on `clutching`, and whether the load characteristic explains it.

    python bench/deviation.py

The L2 deviation (3.3) of p_ch and x_pst from M0 for M1 and M2 with their default cubic Fl2, and
for M1 with M0's PCHIP table instead (the same characteristic as M0). Writes
bench/results/deviation.json and bench/results/deviation.md.
"""

from __future__ import annotations

import epcjax
from epcjax.characteristic import PchipTable
from epcjax.analysis.deviation import l2_deviation
from _common import machine, write

N_SAVE = 1401


def main() -> None:
    ref = epcjax.simulate(epcjax.make_model("m0"), "clutching", n_save=N_SAVE)
    variants = {
        "M1 (cubic Fl2, default)": epcjax.make_model("m1"),
        "M1 with M0's PCHIP table": epcjax.make_model("m1", params=epcjax.Params(load=PchipTable.default())),
        "M2 (cubic Fl2, default)": epcjax.make_model("m2"),
    }
    rows = {}
    for label, model in variants.items():
        tr = epcjax.simulate(model, "clutching", n_save=N_SAVE)
        rows[label] = {s: float(l2_deviation(tr.t, ref.state(s), tr.state(s))) for s in ("p_ch", "x_pst")}
    m = machine()
    lines = [f"L2 deviation (3.3) from M0 on `clutching` [%]; default solver; {m['date']}.", "",
             "| model | eps p_ch [%] | eps x_pst [%] |", "|---|---|---|"]  # fmt: skip
    lines += [f"| {k} | {v['p_ch']:.2f} | {v['x_pst']:.2f} |" for k, v in rows.items()]
    write("deviation", {"machine": m, "scenario": "clutching", "reference": "m0", "rows": rows}, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
