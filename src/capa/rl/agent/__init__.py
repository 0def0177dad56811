"""The novelty-aware ABA learner's parts: a forward model of the environment learned from the
agent's own transitions, and a detector calibrated on that model's errors."""
