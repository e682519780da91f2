"""Flax models: SigLIP, Gemma, PaliGemma (and, later, the diffusion atomic policy)."""
