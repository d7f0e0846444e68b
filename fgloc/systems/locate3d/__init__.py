"""Locate3D (`../shared/papers/locate3d.txt`): nodes measure each other's range and angle of
arrival in their own body frames, orientations unknown; positions and orientations are
estimated together."""
