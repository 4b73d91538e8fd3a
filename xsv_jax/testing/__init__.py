"""Helpers for tests: writing torch.save-format checkpoints without torch."""
