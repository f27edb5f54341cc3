"""Tracking experts without RL: receding-horizon iLQR in MuJoCo around each reference."""
