"""Decode a recorded log into a signal table aligned on the TCU's step tick (``rig export``)."""

from rig.export.table import StepTable, pairs_by_tick, step_table, write_csv

__all__ = ["StepTable", "pairs_by_tick", "step_table", "write_csv"]
