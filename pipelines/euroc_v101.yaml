# EuRoC MAV V1_01_easy: ${DATA_ROOT}/V1_01_easy/mav0/cam0|cam1 (ASL layout), grayscale 752x480.
#   make dataset SEQ=euroc_v101 DATA_ROOT=/path/to/euroc
name: euroc_v101
source:
  kind: euroc
  root: ${DATA_ROOT}
  sequences: [V1_01_easy]
d_thr: 0.025                # metres / radians, the paper's EuRoC threshold
# A per-DoF d_thr from what stereo can tolerate (drift geometry; 1 px rows, 2 % depth):
#   calq-datagen threshold --calib ${DATA_ROOT}/V1_01_easy --format euroc \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
# printed for this rig (cam0/cam1):
# d_thr: [0.002159, 0.002984, 0.005088, 0.002073, 0.0007759, 0.004564]
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [376, 240]     # half of the raw 752x480
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 256
compression: none
seed: 0
labels: [wode]
method: fast
