"""Switches read from the environment (``ECPLAN_WORK_AHEAD=off`` and the like)."""

from __future__ import annotations

import os

OFF = ("0", "no", "false", "off")
ON = ("1", "yes", "true", "on")


def flag(name: str, default: bool) -> bool:
    """Whether the switch ``name`` is on: off for 0 / no / false / off, on for 1 / yes /
    true / on (any case), ``default`` when unset or anything else."""
    value = os.environ.get(name, "").strip().lower()
    if value in OFF:
        return False
    if value in ON:
        return True
    return default
