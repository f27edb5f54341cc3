"""Expert datasets for training the NPMP: noisy rollouts (behavioural cloning) and LFPC."""
