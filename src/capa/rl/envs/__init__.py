"""Gymnasium environments: `capa/CartPoleABA-v0` (scalar) and its vectorised twin."""

from gymnasium.envs.registration import register, registry

from capa.rl.envs.cartpole_aba import CartPoleABA
from capa.rl.envs.vector import CartPoleABAVector

if "capa/CartPoleABA-v0" not in registry:
    register(
        id="capa/CartPoleABA-v0",
        entry_point="capa.rl.envs.cartpole_aba:CartPoleABA",
        vector_entry_point="capa.rl.envs.vector:CartPoleABAVector",
    )

__all__ = ["CartPoleABA", "CartPoleABAVector"]
