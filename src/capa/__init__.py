"""capa: notice when the world has changed, and adapt without retraining from scratch."""

__version__ = "0.1.0"

from capa import gym_hook  # noqa: E402 - after the version, which the build reads

gym_hook.install()  # `import capa` registers capa/CartPoleABA-v0 and capa/HRITaskSelect-v0
