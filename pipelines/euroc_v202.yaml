# EuRoC MAV V2_02_medium: ${DATA_ROOT}/V2_02_medium/mav0/cam0|cam1 (ASL layout), grayscale 752x480.
#   make dataset SEQ=euroc_v202 DATA_ROOT=/path/to/euroc
name: euroc_v202
source:
  kind: euroc
  root: ${DATA_ROOT}
  sequences: [V2_02_medium]
d_thr: 0.025                # metres / radians, the paper's EuRoC threshold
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
