"""Latent-space tools on a trained NPMP: latent optimisation, PCA of latent trajectories, splicing."""
