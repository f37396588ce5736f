"""cablectl: control software for a two-segment cable-driven continuum robot."""

from cablectl.errors import CablectlError

__all__ = ["CablectlError", "__version__"]
__version__ = "0.1.0"
