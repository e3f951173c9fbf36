# KITTI raw 2011_09_26: every 2011_09_26 drive under ${DATA_ROOT} (a folder holding 2011_09_26/ with
# calib_cam_to_cam.txt and the drive folders); raw "_extract" images preferred over "_sync".
#   make dataset SEQ=kitti_0926 DATA_ROOT=/path/to/kitti
name: kitti_0926
source:
  kind: kitti
  root: ${DATA_ROOT}
  drives: ["2011_09_26_drive_*"]
  cameras: ["02", "03"]
  prefer: extract
d_thr: 0.05                 # metres / radians, the paper's KITTI threshold
# A per-DoF d_thr from what stereo can tolerate (drift geometry; 1 px rows, 2 % depth):
#   calq-datagen threshold --calib ${DATA_ROOT}/2011_09_26/calib_cam_to_cam.txt \
#     --max-misalignment-px 1.0 --max-depth-error 0.02
# printed for this rig (cameras 02/03, raw):
# d_thr: [0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495]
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
