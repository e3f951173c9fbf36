# The embedded default: a procedural street scene rendered through the KITTI 2011_09_26
# camera 02/03 calibration (raw 1392x512 with its lens distortion) into data/synthetic/ the
# first time it is needed, then reused. `make dataset` runs this pipeline.
# The drift geometry (docs/drift.md): the right camera truly drifted while the stored
# calibration stays, as on a deployed rig; its labels are what a drift shows (method section 10:
# misalignment_px, depth_error; wode too), and `make train` learns misalignment_px
# (docs/experiments/networks.md). The paper's reproduction (paper geometry, WODE) is pipelines/synthetic_paper.yaml.
name: synthetic
source:
  kind: synthetic
  root: data/synthetic
  frames: 80
  seed: 0
geometry: drift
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
labels: [wode, misalignment_px, depth_error]   # method section 10; + e_epi on request
drift_split: {samples_per_frame: 8}   # the test frames, right camera truly drifted (as large as test)
# sequence_split: {groups: 20, frames: 10}  # 20 runs of 10 consecutive unseen frames, one true
#                                          # drift each (calq-train eval --frames K); docs/drift.md
# sampling: balanced   # train and seen draws flat in wode on [0, L_hi] (default uniform, the
#                      # paper's; test, drift, sequence stay uniform); docs/sampling.md
method: fast
