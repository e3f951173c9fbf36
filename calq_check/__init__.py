"""calq_check: the on-board product. Is this rig's stored calibration still good enough?

``calq-check check`` judges one raw pair or the running median over many, ``calq-check
monitor`` a stream frame by frame; the verdict (valid / recalibrate / uncertain) is taken
against the user's tolerance per label (:mod:`calq_check.verdict`) with the sigma of a median
of n frames (:mod:`calq_check.aggregate`). The predictor is a CalQNet checkpoint trained by
:mod:`calq_train` (:mod:`calq_check.check`); live frames come from a folder, a ROS bag or a
frame source (:mod:`calq_check.frames`).
"""
