"""NPMP Studio: neural probabilistic motor primitives for the CMU humanoid, with a browser tool.

``npmp_studio.Studio`` is the façade the CLI, the app and the tests call.
"""

from npmp_studio.facade import Studio

__all__ = ["Studio"]
