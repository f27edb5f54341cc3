"""Reuse of the motor primitives (paper Sec. 3.3): high-level policies that act in the NPMP's
latent space through the frozen decoder, on go-to-target and target-speed tasks."""
