"""CAN-bus hardware-in-the-loop rig for automatic-transmission hydraulics.

The CAN matrix and the shipped models are package data (``rig/dbc/``,
``rig/models/``), found through :mod:`importlib.resources`, so a wheel carries
them; a checkout shows them at its top as ``dbc/`` and ``models/`` (symlinks).
"""

from importlib.resources import files
from pathlib import Path

__version__ = "0.1.0"

#: The installed package's data directory (a real directory: the rig is never imported from a zip).
_DATA = Path(str(files(__name__)))
#: The CAN matrix every codec loads by default.
DBC_PATH = _DATA / "dbc" / "transmission_hil.dbc"
#: The shipped trained models (``mpc.npz``, ``apc.npz``, ``combined.npz``, ``baselines/``).
MODELS_DIR = _DATA / "models"
#: The source checkout's root (``docs/`` lives there); meaningful only when run from a checkout.
PROJECT_ROOT = _DATA.parent
