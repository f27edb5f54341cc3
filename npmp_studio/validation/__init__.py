"""Validation studies on single experts (the paper's Sec. 3.1, Fig. 3)."""
