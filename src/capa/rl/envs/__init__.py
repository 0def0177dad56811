"""Gymnasium environments: `capa/CartPoleABA-v0` (scalar) and its vectorised twin, and
`capa/HRITaskSelect-v0` (response-set choice over a knowledge base's observations)."""

from gymnasium.envs.registration import register, registry

from capa.rl.envs.cartpole_aba import CartPoleABA
from capa.rl.envs.hri import HRITaskSelect
from capa.rl.envs.vector import CartPoleABAVector

if "capa/CartPoleABA-v0" not in registry:
    register(
        id="capa/CartPoleABA-v0",
        entry_point="capa.rl.envs.cartpole_aba:CartPoleABA",
        vector_entry_point="capa.rl.envs.vector:CartPoleABAVector",
    )
if "capa/HRITaskSelect-v0" not in registry:
    register(id="capa/HRITaskSelect-v0", entry_point="capa.services.taskset:make_env")

__all__ = ["CartPoleABA", "CartPoleABAVector", "HRITaskSelect"]
