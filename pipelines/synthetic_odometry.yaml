# A 300-frame drive (30 s at 10 Hz) of the procedural street, rendered through the KITTI
# 2011_09_26 camera 02/03 calibration, with exact ground-truth poses: the sequence of the
# odometry-coupled evaluation (`calq-datagen odometry pipelines/synthetic_odometry.yaml ...`,
# see BENCHMARKS.md). It is also a valid generator pipeline.
name: synthetic_odometry
source:
  kind: synthetic
  root: data/synthetic_odometry
  frames: 300
  seed: 0
d_thr: 0.05
# A per-DoF d_thr from what stereo can tolerate (drift geometry; 1 px rows, 2 % depth):
#   calq-datagen threshold --calib data/synthetic_odometry/2011_09_26/calib_cam_to_cam.txt \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
# printed for this rig (the same KITTI 2011_09_26 02/03 calibration as synthetic.yaml):
# d_thr: [0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495]
range_factor: 1.5
samples_per_frame: 4
seen_samples_per_frame: 1
output_size: [696, 256]
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 64
compression: none
seed: 0
labels: [wode]
method: fast
