"""The NPMP: trajectory encoder, AR(1) latent prior, decoder policy; training and imitation."""
