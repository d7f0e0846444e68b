"""Locate3D (`../shared/papers/locate3d.txt`): nodes measure each other's range and angle of
arrival in their own body frames, orientations unknown; positions and orientations are
estimated together.

Where it stands apart: Locate3D does not plug into the estimator (`fgloc.estimator`: its
`policy.Plugin` hooks, the online tracker, the batch smoother, the round loop). It is an
offline solver of one static network of peers, run by `fgloc network` on a peer log:
`network.py` makes every node a Pose3 and every `peer` record a bearing-range factor, from a
start built without any prior layout (`initialize.py`, refined per rigid group by
`relax.py`), grown and solved in the order the rigidity rules place the nodes
(`rigidity.py`, `incremental.py`). `virtual.py` turns a camera's tracks into virtual anchors
(`fix` records for the estimator); `plan.py` plans which links to measure. It shares the
records, the log format and the factors with the estimator, not the frontend: `fgloc track`
does not follow a moving peer network, and on a peer log it says to use `fgloc network`.
"""
