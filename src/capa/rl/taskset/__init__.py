"""Seed 000's task-set policy: its environment, PPO policy, training and tuning."""
