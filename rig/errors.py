"""One exception hierarchy for the rig.

Every error a user can cause (bad file, bad option, bad frame) derives from
:class:`RigError`; the CLI prints it as one line and exits non-zero, without a
traceback. Anything else is a bug and keeps its traceback.
"""


class RigError(Exception):
    """Base class of every error the rig reports to the user."""

    exit_code = 2


class ConfigError(RigError):
    """A parameter file, option or configuration value is invalid."""


class ProfileError(RigError):
    """An excitation profile or preset is invalid."""


class LogFormatError(RigError):
    """A CAN log file is missing, unreadable or lacks what is needed."""


class ModelFileError(RigError):
    """A model file is corrupt, incompatible or missing."""


class BusError(RigError):
    """The CAN bus cannot be opened, or the connection was lost."""

    exit_code = 3


class E2EError(RigError):
    """A frame failed its AUTOSAR E2E check, DLC check or range check.

    ``reason`` is one of ``crc``, ``counter``, ``dlc``, ``range``, ``unknown``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class ExperimentError(RigError):
    """An experiment, campaign or demo stage failed."""

    exit_code = 1


class StageError(ExperimentError):
    """A stage of ``rig demo`` failed; ``stage`` names it, the message says why."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"stage '{stage}' failed: {reason}")
        self.stage = stage
        self.reason = reason
