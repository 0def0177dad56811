"""The world a `capa kb synth` config names: the pseudo-word world (`capa.synth`), the activity
world (`capa.synth_activity`) or a member of the randomized family (`capa.synth_family`).
Above all three, so that none of them imports another's caller."""

from __future__ import annotations

from capa.synth import SynthConfig, World
from capa.synth_activity import ActivityWorld
from capa.synth_family import FamilyWorld


def make_world(cfg: SynthConfig) -> World | ActivityWorld:
    if cfg.world == "family":
        return FamilyWorld(cfg)
    if cfg.world == "activity":
        return ActivityWorld(cfg)
    return World(cfg)
