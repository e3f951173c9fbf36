"""calq_train: train, evaluate, export and run CalQNet on prebuilt calq shards."""
