"""IPOPT's options as the IPOPT in CasADi's wheel documents them: the names, each one's type
and range, and a string option's values.

The scenario contract checks ``solver.ipopt`` and the stage-wise ``cold_ipopt``,
``warm_ipopt`` and ``fine_warm_ipopt`` against this table, so that a misspelt name or a value
out of range is rejected with its JSON path when the scenario is validated: before anything
is queued or built. (IPOPT itself would stop the solve: CasADi raises on an unknown name,
IPOPT returns Invalid_Option on a bad value, and it truncates a fractional integer silently.)

Standard library only at import (``scenario`` imports it). The table is ``ipopt_options.json``
beside this module, written from the installed IPOPT's own documentation
(``print_options_documentation``) by

    python -m worker.planning.ipopt_options           # rewrite the table
    python -m worker.planning.ipopt_options --check   # exit 1 if it is not the installed one's
"""

from __future__ import annotations

import argparse
import difflib
import functools
import json
import math
import re
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

TABLE = Path(__file__).with_name("ipopt_options.json")

# text mode: "tol    0 <  (      1e-08) <  +inf", "mu_strategy    ("monotone")"
_NUMERIC = re.compile(
    r"^(?P<name>\w+)\s*(?P<lo>[-+\d.einf]+)\s+(?P<lo_op><=?)\s+\(\s*(?P<default>\S+)\)\s+"
    r"(?P<hi_op><=?)\s+(?P<hi>\S+)\s*$"
)
_STRING = re.compile(r'^(?P<name>\w+)\s*\("(?P<default>.*)"\)\s*$')  # long names touch it
_VALUE = re.compile(r"^\s+- (?P<value>\S+)\s")
# doxygen mode: "\anchor OPT_tol" ... "The valid range for this real option is ..."
_ANCHOR = re.compile(r"^\\anchor OPT_(?P<name>\w+)\s*$")
_KIND = re.compile(r"this (?P<kind>real|integer|string) option")


# options IPOPT accepts but leaves out of its printed documentation (its "Undocumented"
# category), in the table all the same: ecplan sets sb (no banner) itself
UNDOCUMENTED = {
    "sb": {"type": "string", "values": ["yes", "no"]},
    "suppress_all_output": {"type": "string", "values": ["yes", "no"]},
}


@functools.cache
def table() -> dict[str, dict[str, Any]]:
    """{name: {"type": "real" | "integer" | "string", "lower", "lower_strict", "upper",
    "upper_strict" (numbers; None: unbounded), "values" (strings; None: any)}}."""
    return json.loads(TABLE.read_text())


@functools.cache
def path_options() -> frozenset[str]:
    """The options whose value is any string: a file or library on the machine that runs
    IPOPT (output_file, option_file_name, hsllib, pardisolib)."""
    return frozenset(k for k, v in table().items() if v["type"] == "string" and v["values"] is None)


def _bound_text(name: str, spec: dict[str, Any]) -> str:
    parts = []
    if spec["lower"] is not None:
        parts.append(f"{spec['lower']:g} {'<' if spec['lower_strict'] else '<='}")
    parts.append(name)
    if spec["upper"] is not None:
        parts.append(f"{'<' if spec['upper_strict'] else '<='} {spec['upper']:g}")
    return " ".join(parts)


def _in_range(x: float, spec: dict[str, Any]) -> bool:
    lo, hi = spec["lower"], spec["upper"]
    if lo is not None and (x <= lo if spec["lower_strict"] else x < lo):
        return False
    return not (hi is not None and (x >= hi if spec["upper_strict"] else x > hi))


MAX_SUGGESTIONS = 10  # unknown option names of one field that get a "did you mean"


def option_problems(where: str, options: Mapping[str, Any]) -> list[str]:
    """What is wrong with ``options`` (IPOPT's names and values), one message per option,
    each starting with its JSON path ``where.name``."""
    known = table()
    if len(options) > len(known):  # some are not IPOPT's: one message, not thousands
        return [f"{where} holds {len(options)} options, more than IPOPT has ({len(known)})"]
    out: list[str] = []
    unknown = 0
    for name, value in options.items():
        path = f"{where}.{name}"
        spec = known.get(name)
        if spec is None:
            unknown += 1  # a suggestion costs ~1 ms: for the first few only
            close = (
                difflib.get_close_matches(name, list(known), n=1, cutoff=0.75)
                if unknown <= MAX_SUGGESTIONS
                else []
            )
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            out.append(f"{path} is not an IPOPT option{hint}")
            continue
        kind = spec["type"]
        if kind == "string":
            values = spec["values"]
            if not isinstance(value, str):
                out.append(f"{path} must be a string (got {value!r})")
            elif values is not None and value.lower() not in {v.lower() for v in values}:
                out.append(f"{path} must be one of {', '.join(values)} (got {value!r})")
            continue
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isfinite(value):
            want = "an integer" if kind == "integer" else "a finite number"
            out.append(f"{path} must be {want} (IPOPT's {kind} option, got {value!r})")
        elif kind == "integer" and not float(value).is_integer():
            out.append(f"{path} must be an integer (got {value!r})")
        elif not _in_range(float(value), spec):
            out.append(f"{path} must satisfy {_bound_text(name, spec)} (got {value!r})")
    return out


# ------------------------------------------------------------------ from the installed IPOPT
def _documentation(mode: str) -> str:
    """IPOPT's printed option documentation (every option, advanced ones too) in ``mode``
    (``text`` or ``doxygen``), written to a file as IPOPT builds its options."""
    import casadi as ca

    x = ca.SX.sym("x")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "options.txt"
        opts = {
            "ipopt.print_options_documentation": "yes",
            "ipopt.print_advanced_options": "yes",
            "ipopt.print_options_mode": mode,
            "ipopt.print_level": 0,
            "ipopt.file_print_level": 5,
            "ipopt.output_file": str(path),
            "ipopt.sb": "yes",
            "print_time": False,
        }
        ca.nlpsol("options", "ipopt", {"x": x, "f": x**2}, opts)
        return path.read_text()


def _number(text: str) -> float | None:
    return None if text in ("-inf", "+inf") else float(text)


def document() -> dict[str, dict[str, Any]]:
    """The table, parsed from the installed IPOPT's documentation (needs casadi): ranges and
    values from the text mode, each option's type from the doxygen mode (the text mode
    prints an integer's and a whole real's defaults alike)."""
    kinds: dict[str, str] = {}
    name = None
    for line in _documentation("doxygen").splitlines():
        m = _ANCHOR.match(line)
        if m:
            name = m["name"]
            continue
        k = _KIND.search(line)
        if name is not None and k and name not in kinds:
            kinds[name] = k["kind"]
    out: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for line in _documentation("text").splitlines():
        if m := _NUMERIC.match(line):
            current = {
                "type": kinds[m["name"]],
                "lower": _number(m["lo"]),
                "lower_strict": m["lo_op"] == "<",
                "upper": _number(m["hi"]),
                "upper_strict": m["hi_op"] == "<",
                "values": None,
            }
            out[m["name"]] = current
        elif m := _STRING.match(line):
            current = {"type": "string", "values": []}
            out[m["name"]] = current
        elif current is not None and current["type"] == "string" and (v := _VALUE.match(line)):
            current["values"].append(v["value"])
    for spec in out.values():
        if spec["type"] == "string" and (not spec["values"] or "*" in spec["values"]):
            spec["values"] = None  # any string (a file name, a library)
    out.update(UNDOCUMENTED)
    missing = sorted(set(kinds) - set(out))
    if missing:
        raise RuntimeError(f"IPOPT documents options the parser did not read: {missing}")
    return dict(sorted(out.items()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m worker.planning.ipopt_options", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--check", action="store_true", help="compare, do not write")
    a = ap.parse_args(argv)
    rows = [f" {json.dumps(k)}: {json.dumps(v)}" for k, v in document().items()]
    text = "{\n" + ",\n".join(rows) + "\n}\n"  # an option a line
    if a.check:
        same = TABLE.exists() and TABLE.read_text() == text
        print(f"{TABLE.name}: {'the installed IPOPT' + chr(39) + 's' if same else 'OUT OF DATE'}")
        return 0 if same else 1
    TABLE.write_text(text)
    print(f"wrote {TABLE} ({len(json.loads(text))} options)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
