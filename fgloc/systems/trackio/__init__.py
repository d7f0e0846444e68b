"""TrackIO (Dhekne et al.): its protocols as models."""
