"""Shared specs (features, labels, skeleton; numpy only), the humanoid retargeting and BVH export (numpy,
numba) and the networks (torch, in their own modules)."""
