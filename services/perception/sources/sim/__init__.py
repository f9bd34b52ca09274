"""The simulated camera (SPEC section 5): ``type = "sim"``."""

from laif.services.perception.sources.sim.config import SimSourceConfig

__all__ = ["SimSourceConfig"]
