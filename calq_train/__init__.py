"""calq_train: train, evaluate and export CalQNet on prebuilt calq shards (the on-board check
of a rig is calq_check, the calq-check command)."""
