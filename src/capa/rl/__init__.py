"""Reinforcement learning: the ABA cart-pole environments, learners and experiment."""
