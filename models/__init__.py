"""Shared specs (features, labels, skeleton; numpy only) and the networks (torch, in their own modules)."""
