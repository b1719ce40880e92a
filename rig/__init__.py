"""CAN-bus hardware-in-the-loop rig for automatic-transmission hydraulics."""

from pathlib import Path

__version__ = "0.1.0"

#: Repository root: holds ``dbc/`` (the CAN matrix) and ``models/`` (shipped models).
PROJECT_ROOT = Path(__file__).resolve().parent.parent
DBC_PATH = PROJECT_ROOT / "dbc" / "transmission_hil.dbc"
MODELS_DIR = PROJECT_ROOT / "models"
