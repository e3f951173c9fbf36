# The paper's reproduction: CalQNet on WODE (the paper's label), the budget of
# pipelines/train_small.yaml, on the paper geometry's shards:
#   make dataset SEQ=synthetic_paper
#   make train SEQ=synthetic_paper TRAIN_CONFIG=pipelines/train_paper.yaml
epochs: 8
batch_size: 16
lr: 3.0e-4                  # 3x the method's 1e-4: few epochs to get somewhere
lr_step_epochs: 20          # halved every 20 epochs (the method)
lr_gamma: 0.5
dropout: 0.5
labels: [wode]              # one output each, out of wode, misalignment_px, depth_error;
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
