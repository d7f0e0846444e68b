"""The systems fgloc is measured against: naive multilateration and TrackIO's own solver."""
