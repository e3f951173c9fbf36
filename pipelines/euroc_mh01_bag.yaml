# EuRoC MAV MH_01_easy from the official ROS 1 bag (needs the ros extra: pip install 'calq[ros]'):
#   ${DATA_ROOT}/MH_01_easy.bag            /cam0/image_raw, /cam1/image_raw (mono8, 752x480, 20 Hz)
#   ${DATA_ROOT}/MH_01_easy/mav0/          cam0/sensor.yaml, cam1/sensor.yaml of the ASL zip (the
#                                          bag has no CameraInfo); a Kalibr camchain works too
#   make dataset SEQ=euroc_mh01_bag DATA_ROOT=/path/to/euroc
# Same frame ids (MH_01_easy/<stamp ns>) and samples as euroc_mh01 (euroc.yaml) on the ASL folder.
name: euroc_mh01_bag
source:
  kind: rosbag
  root: ${DATA_ROOT}
  bags: [MH_01_easy.bag]
  left_topic: /cam0/image_raw
  right_topic: /cam1/image_raw
  calibration: ${DATA_ROOT}/MH_01_easy/mav0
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
