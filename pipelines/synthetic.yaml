# The embedded default: a procedural street scene rendered through the KITTI 2011_09_26
# camera 02/03 calibration (raw 1392x512 with its lens distortion) into data/synthetic/ the
# first time it is needed, then reused. `make dataset` runs this pipeline.
name: synthetic
source:
  kind: synthetic
  root: data/synthetic
  frames: 80
  seed: 0
d_thr: 0.05                 # metres / radians, as for the KITTI rig it imitates
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [696, 256]     # half of the raw 1392x512
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 64
compression: none
seed: 0
labels: [wode]
method: fast
