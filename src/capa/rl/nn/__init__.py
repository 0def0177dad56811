"""Networks shared by the learners: stacked per-trial layers, the one PPO, threads."""
