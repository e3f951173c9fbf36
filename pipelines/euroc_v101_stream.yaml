# EuRoC MAV V1_01_easy, the 40-frame stream of a parked vehicle (shared/data/euroc_stream:
# raw 752x480 grayscale, 20 Hz, one still scene): for streams and decisions over many frames
# (calq-check monitor), not for training diversity.
#   make dataset SEQ=euroc_v101_stream DATA_ROOT=../shared/data/euroc_stream
name: euroc_v101_stream
source:
  kind: euroc
  root: ${DATA_ROOT}
  sequences: [V1_01_easy]
geometry: drift
depth: sgbm
# The tolerance-derived d_thr of this rig (1 px rows, 2 % depth):
#   calq-datagen threshold --calib ${DATA_ROOT}/V1_01_easy --format euroc \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
d_thr: [0.002159, 0.002984, 0.005088, 0.002073, 0.0007759, 0.004564]
# the paper's EuRoC threshold, for a reproduction: d_thr: 0.025
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [376, 240]     # half of the raw 752x480
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 128
compression: none
seed: 0
labels: [wode, misalignment_px, depth_error]
method: fast
