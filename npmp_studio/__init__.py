"""NPMP Studio: neural probabilistic motor primitives for the CMU humanoid, with a browser tool."""
