"""Campaigns and process supervision.

- :class:`Supervisor`: start rig processes with a ready handshake, stop whole process
  groups (stop signal, then ``SIGKILL``) on every exit path.
- :func:`run_campaign` / :func:`run_experiment`: presets through ``rig log``,
  ``rig tcu`` and :class:`rig.excite.Exciter`, one checked log per experiment.

Names are imported lazily: the supervisor needs neither python-can nor the plant.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

#: The campaign's presets in order: identification first (the paper's two, and combined-id for
#: the coupled combined model), then the paper's five validations.
CAMPAIGN_PRESETS = (
    "mpc-id",
    "apc-id",
    "combined-id",
    "mpc-slow",
    "mpc-step",
    "apc-slow",
    "apc-step",
    "combined",
)

_EXPORTS = {
    "CampaignConfig": "rig.campaign.campaign",
    "ExperimentRecord": "rig.campaign.campaign",
    "bus_args_from_namespace": "rig.campaign.campaign",
    "check_log": "rig.campaign.campaign",
    "namespace_from_bus_args": "rig.campaign.campaign",
    "run_campaign": "rig.campaign.campaign",
    "run_experiment": "rig.campaign.campaign",
    "ChildProcess": "rig.campaign.supervisor",
    "Supervisor": "rig.campaign.supervisor",
    "sigterm_as_interrupt": "rig.campaign.supervisor",
}

__all__ = ["CAMPAIGN_PRESETS", *_EXPORTS]


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
