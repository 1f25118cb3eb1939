"""A plan result as CSV, one row per knot (interval quantities on the row of their start)."""

from __future__ import annotations

import csv
import io

from worker.planning.result import PlanResult


def result_csv(result: PlanResult) -> str:
    tr = result.trajectory
    n_knots = len(tr.t)
    header = ["k", "t"]
    columns: list[list[float | None]] = []

    def add(name: str, values: list[float]) -> None:
        header.append(name)
        columns.append(list(values) + [None] * (n_knots - len(values)))

    for b in tr.bodies:
        for j, c in enumerate(b.coordinates):
            add(f"{b.name}.{c}", [row[j] for row in b.q])
        for j, c in enumerate(b.coordinates):
            add(f"{b.name}.v{c}", [row[j] for row in b.v])
        if b.u:
            for j in range(len(b.u[0])):
                add(f"{b.name}.u{j}", [row[j] for row in b.u])
    for c in tr.contacts:
        add(f"{c.name}.normal", c.normal)
        add(f"{c.name}.tangential", c.tangential)
        add(f"{c.name}.gap", c.gap)
        add(f"{c.name}.sliding_velocity", c.sliding_velocity)

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for k in range(n_knots):
        row: list[object] = [k, repr(tr.t[k])]
        row += ["" if col[k] is None else repr(col[k]) for col in columns]
        w.writerow(row)
    return buf.getvalue()
