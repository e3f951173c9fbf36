"""Pure geometry: the stereo calibration model, disturbances, rectification and its validity
crop, the WODE label, the epipolar error and the sample pipeline that chains them.

Nothing here reads or writes files or imports h5py, click or tqdm (a test keeps it so)."""
