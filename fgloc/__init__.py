"""fgloc: factor-graph UWB localisation and tracking on GTSAM (TrackIO, Locate3D, PnPLoc)."""

__version__ = "0.1.0"
