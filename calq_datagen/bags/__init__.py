"""ROS 1 and ROS 2 bags, read below both the calibration formats and the frame sources.

:mod:`.messages` finds bags, opens them and reads one message by reference (images decoded to
calq's arrays); :mod:`.calibration` reads the stereo calibration of a bag's
``sensor_msgs/CameraInfo`` topics. :mod:`calq_datagen.formats` (the ``rosbag`` format) and
:mod:`calq_datagen.sources.rosbag` (the frame source) both build on them; nothing here imports
either.
"""
