"""LAIF: Learning by demonstration through Active Incremental data Fusion."""

__version__ = "0.1.0"
