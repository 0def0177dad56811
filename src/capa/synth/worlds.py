"""The world a `capa kb synth` config names: the pseudo-word world (`capa.synth.world`), the activity
world (`capa.synth.activity`) or a member of the randomized family (`capa.synth.family`).
Above all three, so that none of them imports another's caller."""

from __future__ import annotations

from capa.synth.activity import ActivityWorld
from capa.synth.family import FamilyWorld
from capa.synth.world import SynthConfig, World


def make_world(cfg: SynthConfig) -> World | ActivityWorld:
    if cfg.world == "family":
        return FamilyWorld(cfg)
    if cfg.world == "activity":
        return ActivityWorld(cfg)
    return World(cfg)
