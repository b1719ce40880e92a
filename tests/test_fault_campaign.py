"""A fault campaign's sidecar states the ground truth of every scheduled fault."""

from __future__ import annotations

from rig.campaign import CampaignConfig
from rig.campaign.campaign import experiment_meta
from rig.faults import parse_spec
from rig.profiles import build_profile


def test_experiment_meta_lists_the_faults_with_their_onset_step(tmp_path):
    config = CampaignConfig(out_dir=tmp_path)
    profile = build_profile("apc-step")
    specs = [parse_spec("leak:onset=5,magnitude=2,ramp=1"), parse_spec("offset:onset=12.34")]
    meta = experiment_meta(config, profile, seed=3, index=0, faults=specs)
    leak, offset = meta["faults"]
    assert leak == {
        "kind": "leak",
        "onset": 5.0,
        "magnitude": 2.0,
        "ramp": 1.0,
        "duration": 0.0,
        "fault_class": "actuator",
        "code": 1,
        "onset_step": 500,
    }
    assert offset["onset_step"] == 1234 and offset["magnitude"] == 0.3
    assert experiment_meta(config, profile, seed=3, index=0)["faults"] == []
