# EuRoC MAV, one sequence: ${DATA_ROOT}/<sequence>/mav0/cam0|cam1 (ASL layout), grayscale 752x480.
# One recipe for the eleven sequences: euroc_mh01 .. euroc_mh05, euroc_v101 .. euroc_v203 are this
# file with their own name and sequence (MH_01_easy .. V2_03_difficult; calq_datagen.recipes):
#   make dataset SEQ=euroc_mh01 DATA_ROOT=/path/to/euroc
#   calq-datagen generate euroc_v101 --data-root /path/to/euroc --out data/shards/euroc_v101
#   calq-datagen generate euroc --sequence V1_02_medium ...   (the same as generate euroc_v102)
# `calq-datagen pipelines` lists them. A per-DoF d_thr from what stereo can tolerate (drift
# geometry; 1 px rows, 2 % depth), e.g. for V1_01_easy (cam0/cam1):
#   calq-datagen threshold --calib ${DATA_ROOT}/V1_01_easy --format euroc \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
#   d_thr: [0.002159, 0.002984, 0.005088, 0.002073, 0.0007759, 0.004564]
name: euroc_mh01
source:
  kind: euroc
  root: ${DATA_ROOT}
  sequences: [MH_01_easy]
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
