"""Log files: read every format ``rig log`` writes (and candump logs), write them, sidecar metadata.

- :func:`read_frames` (``.log`` candump ``-l`` or plain candump, ``.asc``, ``.blf``, ``.csv``,
  ``.mf4``), BLF containers bounded before they are inflated;
- :func:`open_writer`, :func:`flush_writer`, :class:`RotatingLogWriter` (python-can's writers,
  whole-record flushes);
- :func:`write_sidecar` / :func:`read_sidecar` (``<log>.json``);
- :class:`Recorder`, the engine of ``rig log``; :func:`recover_journal` (``rig log --recover``).
"""

from rig.logio.readers import READ_SUFFIXES, read_frames
from rig.logio.recorder import Recorder, recover_journal
from rig.logio.sidecar import read_sidecar, sidecar_path, write_sidecar
from rig.logio.writers import WRITE_SUFFIXES, RotatingLogWriter, flush_writer, open_writer

__all__ = [
    "READ_SUFFIXES",
    "WRITE_SUFFIXES",
    "Recorder",
    "RotatingLogWriter",
    "flush_writer",
    "open_writer",
    "read_frames",
    "read_sidecar",
    "recover_journal",
    "sidecar_path",
    "write_sidecar",
]
