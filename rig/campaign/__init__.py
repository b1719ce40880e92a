"""Campaigns and process supervision.

- :class:`Supervisor`: start rig processes with a ready handshake, stop whole process
  groups (stop signal, then ``SIGKILL``) on every exit path.
- :func:`run_campaign` / :func:`run_experiment`: presets through ``rig log``,
  ``rig tcu`` and :class:`rig.excite.Exciter`, one checked log per experiment.
"""

from rig.campaign.campaign import (
    CAMPAIGN_PRESETS,
    CampaignConfig,
    ExperimentRecord,
    bus_args_from_namespace,
    check_log,
    namespace_from_bus_args,
    run_campaign,
    run_experiment,
)
from rig.campaign.supervisor import ChildProcess, Supervisor, sigterm_as_interrupt

__all__ = [
    "CAMPAIGN_PRESETS",
    "CampaignConfig",
    "ChildProcess",
    "ExperimentRecord",
    "Supervisor",
    "bus_args_from_namespace",
    "check_log",
    "namespace_from_bus_args",
    "run_campaign",
    "run_experiment",
    "sigterm_as_interrupt",
]
