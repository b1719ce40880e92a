"""Campaigns and process supervision.

- :class:`Supervisor`: start rig processes, wait for their typed ``ready`` report
  and read their ``result`` (:mod:`rig.status`), stop whole process groups (stop
  signal, then ``SIGKILL``) on every exit path.
- :func:`run_campaign` / :func:`run_experiment`: presets (in
  :data:`rig.vocab.CAMPAIGN_ORDER` by default) through ``rig log``, ``rig tcu`` and
  :class:`rig.excite.Exciter`, one checked log per experiment.
- :func:`private_bus_if_needed`: a bus of its own for a campaign or demo that has to
  start one.
- :func:`handle_signals`, :func:`sigterm_as_interrupt`: how a rig command stops on a
  signal, burst-proof.

Names are imported lazily: the supervisor needs neither python-can nor the plant.
"""

from __future__ import annotations

from rig.lazy import lazy_exports

_EXPORTS = {
    "CampaignConfig": "rig.campaign.campaign",
    "ExperimentRecord": "rig.campaign.campaign",
    "bus_args_from_namespace": "rig.campaign.campaign",
    "check_log": "rig.campaign.campaign",
    "namespace_from_bus_args": "rig.campaign.campaign",
    "run_campaign": "rig.campaign.campaign",
    "run_experiment": "rig.campaign.campaign",
    "private_bus": "rig.campaign.privatebus",
    "private_bus_if_needed": "rig.campaign.privatebus",
    "ChildProcess": "rig.campaign.supervisor",
    "Supervisor": "rig.campaign.supervisor",
    "handle_signals": "rig.campaign.supervisor",
    "sigterm_as_interrupt": "rig.campaign.supervisor",
}

__all__ = list(_EXPORTS)


__getattr__ = lazy_exports(__name__, globals(), _EXPORTS)
