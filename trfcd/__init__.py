"""trfcd: real-time tire-road friction estimation over CAN (Ribeiro et al., TDNN with an NLS cross-check)."""

__version__ = "0.1.0"
