"""Odometry-coupled evaluation: does WODE predict when stereo visual odometry breaks?

The method's decisive experiment (``../shared/docs/method.md``, section 8): rectify a whole
sequence with disturbed calibrations, run stereo ORB-SLAM3 on it, and relate the drift and the
failures of the odometry to WODE, to ``e_epi`` and to CalQNet's prediction.

Modules, from pure to I/O:

- :mod:`.vocabulary`: a small DBoW2 ORB vocabulary from the sequence's own frames
  (hierarchical k-medians in Hamming space) and the DBoW2 text format. The official
  ``ORBvoc.txt`` (``--vocabulary``) gives better relocalisation and loop closure.
- :mod:`.groundtruth`: left-camera poses from ``poses.txt`` (synthetic), KITTI OXTS or EuRoC.
- :mod:`.metrics`: ATE and RPE after SE(3) alignment, computed by evo.
- :mod:`.slam`: stereo ORB-SLAM3 through ``pyorbslam3`` (GPL-3.0, the optional extra
  ``slam``); the only module that imports it, lazily.
- :mod:`.trials`: the trials (undisturbed + N disturbances), run in parallel processes with
  resume, ``trials.csv`` and ``summary.json``; :mod:`.worker` runs one trial per process.
- :mod:`.plots`: ATE against WODE and ``e_epi``, success rate per WODE bin.

Nothing here imports ``pyorbslam3`` at import time.
"""
