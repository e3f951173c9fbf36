# `python -m experiments.long train`: the longer documented CPU run of CalQNet on a larger synthetic
# set (pipelines/synthetic_paper.yaml with 16 samples per frame: 1024 train / 256 test pairs at
# 696x256), at a quarter of KITTI's raw size. See BENCHMARKS.md for what it reached.
epochs: 20
batch_size: 16
lr: 3.0e-4                  # 3x the method's 1e-4: few epochs to get somewhere
lr_step_epochs: 8            # halved every 8 epochs (the method: every 20 of many more)
lr_gamma: 0.5
dropout: 0.5
input_size: [348, 128]      # (w, h); area-downscaled from the shards in the loader
grayscale: false
seed: 0
workers: 2
device: auto
norm_samples: 256
max_train_samples: null     # e.g. 2000 to cap an epoch on a large dataset
max_test_samples: null
eval_batch_size: 32
augment:
  enabled: true
  brightness: 20.0          # grey levels, uniform +-
  contrast: 0.2             # factor 1 +- 0.2 about the image mean
  noise_std: 2.0            # grey levels
