"""bench.mumps: MUMPS's statistics per analysis (one IPOPT call, one homotopy stage)."""

from __future__ import annotations

from bench import mumps

BLOCK = """
 Elapsed time in analysis driver=       0.0092
 ------ (3) Operations in node elimination          = {flops}
 ICNTL  (8) Scaling effectively used                =               {scaling}
 INFOG (13) Number of delayed pivots                =              {delayed}
 Elapsed time in factorization driver               =      {t}
 Elapsed time in solve driver=       0.0020
"""


def _factorisation(flops: str, scaling: int, delayed: int, t: float) -> str:
    lines = BLOCK.format(flops=flops, scaling=scaling, delayed=delayed, t=t).splitlines()
    return "\n".join(lines[2:]) + "\n"  # without the analysis line


def test_statistics_are_grouped_by_analysis_and_read_in_order():
    text = (
        " Elapsed time in factorization driver = 9.0\n"  # before any analysis: dropped
        + BLOCK.format(flops="5.611D+06", scaling=-2, delayed=0, t=0.0087)
        + _factorisation("7.610D+08", -2, 45443, 0.3533)
        + _factorisation("1.200D+07", -2, 12, 0.0110)
        + BLOCK.format(flops="4.0E+07", scaling=7, delayed=3, t=0.0413)
    )
    first, second = mumps.parse_mumps(text)
    assert first.factorisations_s == [0.0087, 0.3533, 0.0110]
    assert first.delayed == [0, 45443, 12]
    assert first.flops == [5.611e6, 7.61e8, 1.2e7]
    assert first.scaling == {-2} and len(first.solves_s) == 3
    row = first.row()
    assert row["largest_ms"] == 353.3 and row["delayed_largest"] == 45443
    assert second.row()["factorisations"] == 1 and second.scaling == {7}


def test_the_table_names_stages_only_where_they_pair_up():
    rows = [
        a.row()
        for a in mumps.parse_mumps(BLOCK.format(flops="1D+06", scaling=7, delayed=0, t=0.01) * 2)
    ]
    named = mumps.table(
        rows, [{"name": "soft_0", "iterations": 3}, {"name": "calibrated", "iterations": 5}]
    )
    assert "| soft_0 | 3 | 1 |" in named and "| calibrated | 5 | 1 |" in named
    assert "2 factorisations in 0.02 s" in named and "not paired" not in named
    unnamed = mumps.table(rows, [{"name": "only", "iterations": 8}])
    assert "| analysis 1 | – |" in unnamed and "not paired" in unnamed


def test_one_task_end_to_end(capsys):
    """A real solve in a child process: a row per stage, every stage factorised."""
    assert mumps.main(["disk_push_small"]) == 0
    out = capsys.readouterr().out
    assert "Solve_Succeeded" in out and "'mumps_print_level': 2" in out
    rows = [ln for ln in out.splitlines() if ln.startswith("| ") and not ln.startswith("| stage")]
    assert rows and "analysis" not in rows[0]  # paired with the stages
    for ln in rows:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        assert int(cells[1]) >= 1 and int(cells[2]) >= 1  # iterations, factorisations
