"""Decode a recorded log into a signal table aligned on the TCU's step tick (``rig export``)."""

from rig.export.table import StepTable, step_table, write_csv

__all__ = ["StepTable", "step_table", "write_csv"]
