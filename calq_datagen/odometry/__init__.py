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
- :mod:`.settings`: the evaluation's options (:class:`~.settings.OdometryConfig`), the
  settings every trial shares, a trial's result, and the predictor protocol (the caller hands
  CalQNet in; nothing here imports ``calq_train``).
- :mod:`.store`: the run folder's files (``run.json``, the trials' results), atomic.
- :mod:`.trial`: one trial: labels, the rectified sequence through ORB-SLAM3, its errors;
  :mod:`.worker` runs one per process.
- :mod:`.runner`: the trials in parallel processes, with resume.
- :mod:`.summary`: Spearman tables, bootstrap intervals, the 2 sigma rule, ``trials.csv``
  (pure functions of the results).
- :mod:`.evaluate`: :func:`~.evaluate.evaluate_odometry`, from a sequence's frames to the
  written summary.
- :mod:`.plots`: ATE against WODE and ``e_epi``, success rate per WODE bin.

Nothing here imports ``pyorbslam3`` at import time.
"""
