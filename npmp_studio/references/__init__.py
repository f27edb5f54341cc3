"""Physically consistent references: contact labels, repair, dynamics and the feed-forward nominal.

The stage between ``clips`` (imported, retargeted motion) and ``experts``: it makes each reference
something the humanoid can produce with its feet and its actuators.
"""
