"""Recorded logs on the TCU's step grid: the one aligner, and the signal table of ``rig export``."""

from rig.export.align import AlignedLog, Row, Segment, align_log, pairs_by_tick
from rig.export.table import StepTable, step_table, write_csv

__all__ = [
    "AlignedLog",
    "Row",
    "Segment",
    "StepTable",
    "align_log",
    "pairs_by_tick",
    "step_table",
    "write_csv",
]
