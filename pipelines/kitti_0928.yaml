# KITTI raw 2011_09_28: every 2011_09_28 drive under ${DATA_ROOT} (a folder holding 2011_09_28/ with
# calib_cam_to_cam.txt and the drive folders); raw "_extract" images preferred over "_sync".
#   make dataset SEQ=kitti_0928 DATA_ROOT=/path/to/kitti
name: kitti_0928
source:
  kind: kitti
  root: ${DATA_ROOT}
  drives: ["2011_09_28_drive_*"]
  cameras: ["02", "03"]
  prefer: extract
d_thr: 0.05                 # metres / radians, the paper's KITTI threshold
range_factor: 1.5
samples_per_frame: 8
seen_samples_per_frame: 2
output_size: [696, 256]     # half of the raw 1392x512
alpha: 0.0
split: {ratio: 0.8, seed: 0}
samples_per_shard: 128
compression: none
seed: 0
labels: [wode]
method: fast
