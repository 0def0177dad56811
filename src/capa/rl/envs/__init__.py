"""Gymnasium environments: `capa/CartPoleABA-v0` (scalar) and its vectorised twin (the task-set
environment, `capa/HRITaskSelect-v0`, is `capa.rl.taskset.env`)."""

from capa.gym_hook import register_envs
from capa.rl.envs.cartpole_aba import CartPoleABA
from capa.rl.envs.vector import CartPoleABAVector

register_envs()  # `import capa` has, once Gymnasium was imported; this keeps the module whole alone

__all__ = ["CartPoleABA", "CartPoleABAVector"]
