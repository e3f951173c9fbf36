# `make train`: a short CPU run of CalQNet on data/shards/$(SEQ) (the synthetic default: 504
# train / 136 test pairs at 696x256, drift geometry), shrunk to a quarter of KITTI's raw size so
# that fitting and evaluation finish within 10 minutes on two CPU cores. It learns
# misalignment_px, a label a drift shows (docs/experiments/networks.md: WODE is not learnt on the drift
# geometry); pipelines/train_paper.yaml is the paper's WODE recipe. For the real thing use the
# shards' size (input_size: null), more epochs and a GPU (see the README). Near the tolerance
# judge with the geometric estimator (calq-check without --checkpoint): at 348x128 a network's
# sigma is several pixels.
epochs: 8
batch_size: 16
lr: 3.0e-4                  # 3x the method's 1e-4: few epochs to get somewhere
lr_step_epochs: 20          # halved every 20 epochs (the method)
lr_gamma: 0.5
dropout: 0.5
labels: [misalignment_px]   # one output each, out of wode, misalignment_px, depth_error;
                            # the shards must hold them (pipeline key labels)
# The network and its labels, at their defaults (calq_train/config.py):
# arch: calqnet             # calqnet | left-only | correlation | correlation-centred |
#                           # early-fusion (or --arch)
# label_weights: {}         # {label: weight} of its loss term; a missing label weighs 1.0
# tolerances: {}            # {label: limit} that check and eval judge against; missing: wode 1.0,
#                           # misalignment_px 1.0 (px), depth_error 0.02; keys must be in labels
input_size: [348, 128]      # (w, h); area-downscaled from the shards in the loader
grayscale: false
seed: 0
workers: 2
threads: null               # torch's intra-op threads (null: one per core). 1 was 1.37x faster
                            # end to end on this 2-core machine while other work held a core, and
                            # slower when it was quiet (docs/experiments/training_speed.md)
device: auto
norm_samples: 256
max_train_samples: null     # e.g. 2000 to cap an epoch on a large dataset
max_test_samples: 512
eval_batch_size: 32
augment:
  enabled: true
  brightness: 20.0          # grey levels, uniform +-
  contrast: 0.2             # factor 1 +- 0.2 about the image mean
  noise_std: 2.0            # grey levels
