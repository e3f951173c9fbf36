# The embedded default: a procedural street scene rendered through the KITTI 2011_09_26
# camera 02/03 calibration (raw 1392x512 with its lens distortion) into data/synthetic/ the
# first time it is needed, then reused. `make dataset` runs this pipeline.
# The paper's reproduction (CalQNet's recipe): the paper geometry (the stored calibration
# itself disturbed, the pair re-rectified with it) and the WODE label alone, trained with
#   make dataset SEQ=synthetic_paper
#   make train SEQ=synthetic_paper TRAIN_CONFIG=pipelines/train_paper.yaml
# The shipped default (pipelines/synthetic.yaml) is the drift geometry on misalignment_px.
name: synthetic_paper
source:
  kind: synthetic
  root: data/synthetic
  frames: 80
  seed: 0
geometry: paper
d_thr: 0.05                 # metres / radians, as for the KITTI rig it imitates
# A per-DoF d_thr from what stereo can tolerate (drift geometry; 1 px rows, 2 % depth):
#   calq-datagen threshold --calib data/synthetic/2011_09_26/calib_cam_to_cam.txt \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
# printed for this rig:
# d_thr: [0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495]
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [696, 256]     # half of the raw 1392x512
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 64
compression: none
seed: 0
labels: [wode]              # the paper's label; + misalignment_px, depth_error, e_epi on request
drift_split: {samples_per_frame: 8}   # the test frames, right camera truly drifted (as large as test)
# sequence_split: {groups: 20, frames: 10}  # 20 runs of 10 consecutive unseen frames, one true
#                                          # drift each (calq-train eval --frames K); docs/drift.md
# sampling: balanced   # train and seen draws flat in wode on [0, L_hi] (default uniform, the
#                      # paper's; test, drift, sequence stay uniform); docs/sampling.md
method: fast
