"""Estimation: the graph builder shared by the online tracker (fixed-lag iSAM2) and the
offline batch smoother (whole-log iSAM2), the initialiser of new nodes, and both estimators."""
