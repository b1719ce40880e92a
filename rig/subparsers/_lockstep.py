"""The lockstep options shared by every command that sends experiments in lockstep.

``rig excite``, ``rig campaign`` and ``rig control`` take ``--timeout`` (and the first two
``--window``) the same way. The module's name starts with ``_``, so :mod:`rig.cli` does
not take it for a subcommand.
"""

from __future__ import annotations

import argparse
import math

from rig.errors import ConfigError
from rig.excite import DEFAULT_WINDOW


def add_lockstep_arguments(parser: argparse.ArgumentParser, window: bool = True) -> None:
    """``--timeout`` and (unless ``window`` is false) ``--window``, as every command that
    sends experiments in lockstep takes them; :func:`check_lockstep_arguments` checks them."""
    parser.add_argument(
        "--timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: longest wait for one TCU_Pressure answer (default: %(default)s s)",
    )
    if window:
        parser.add_argument(
            "--window",
            type=int,
            default=DEFAULT_WINDOW,
            metavar="N",
            help="lockstep: commands sent ahead of their answers; the TCU still steps once per "
            "command in order, so results do not depend on it (default: %(default)s)",
        )


def check_lockstep_arguments(args: argparse.Namespace) -> None:
    """:class:`ConfigError` for a ``--timeout`` not positive and finite, a ``--window`` below 1."""
    if not 0 < args.timeout < math.inf:  # also refuses NaN
        raise ConfigError(f"--timeout {args.timeout}: must be positive and finite")
    if getattr(args, "window", 1) < 1:
        raise ConfigError(f"--window {args.window}: must be at least 1")
