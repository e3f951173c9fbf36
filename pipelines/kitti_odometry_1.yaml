# KITTI odometry excerpt 1 (shared/data/kitti_odometry/KITTI_sequence_1: 51 rectified gray
# pairs, 1226x370): the deployed rig's drift geometry with the harm labels, parallax from SGBM.
#   make dataset SEQ=kitti_odometry_1 DATA_ROOT=../shared/data/kitti_odometry
name: kitti_odometry_1
source:
  kind: kitti_odometry
  root: ${DATA_ROOT}
  sequences: [KITTI_sequence_1]
geometry: drift
depth: sgbm
# The tolerance-derived d_thr of this rig (1 px rows, 2 % depth):
#   calq-datagen threshold --calib ${DATA_ROOT}/KITTI_sequence_1/calib.txt \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
d_thr: [0.01053, 0.01456, 0.02472, 0.001382, 0.0004774, 0.002825]
# the paper's KITTI threshold, for a reproduction: d_thr: 0.05
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [348, 105]     # about 1/3.5 of the native size (docs/experiments/networks.md)
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 128
compression: none
seed: 0
labels: [wode, misalignment_px, depth_error]
method: fast
