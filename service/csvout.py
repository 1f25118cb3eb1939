"""A plan result as CSV, one row per knot. An interval's quantities (contact values, a hand's
u) sit on the row of the knot they belong to as ``PlanResult.sample_contact`` holds them:
the interval's start under the penalty model ([t_k, t_{k+1}): its midpoint's), its end
under time stepping ((t_k, t_{k+1}]: the impulse λ_{k+1}, the gap at q_{k+1}, u = Δv/h of
v_{k+1}; they had sat a row early, beside the knot before the contact they describe). A knot
with no interval (the last under the penalty model, the first under time stepping) has an
empty cell there. Numbers are written as in the result JSON: NaN and the infinities as
"NaN", "Infinity", "-Infinity"."""

from __future__ import annotations

import csv
import io
import math

from worker.planning.result import PlanResult


def result_csv(result: PlanResult) -> str:
    tr = result.trajectory
    n_knots = len(tr.t)
    header = ["k", "t"]
    columns: list[list[float | None]] = []
    end = 1 if result.scenario.contact_model.type == "time_stepping" else 0  # see above

    def add(name: str, values: list[float], shift: int = 0) -> None:
        header.append(name)
        col: list[float | None] = [None] * shift + list(values)
        columns.append(col + [None] * (n_knots - len(col)))

    for b in tr.bodies:
        for j, c in enumerate(b.coordinates):
            add(f"{b.name}.{c}", [row[j] for row in b.q])
        for j, c in enumerate(b.coordinates):
            add(f"{b.name}.v{c}", [row[j] for row in b.v])
        if b.u:
            for j in range(len(b.u[0])):
                add(f"{b.name}.u{j}", [row[j] for row in b.u], end)
    for c in tr.contacts:
        add(f"{c.name}.normal", c.normal, end)
        add(f"{c.name}.tangential", c.tangential, end)
        add(f"{c.name}.gap", c.gap, end)
        add(f"{c.name}.sliding_velocity", c.sliding_velocity, end)

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for k in range(n_knots):
        row: list[object] = [k, _number(tr.t[k])]
        row += ["" if col[k] is None else _number(col[k]) for col in columns]
        w.writerow(row)
    return buf.getvalue()


def _number(x: float) -> str:
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    return repr(x)
