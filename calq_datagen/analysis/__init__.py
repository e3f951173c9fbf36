"""Analysis of datasets and labels: shard statistics and histograms (:mod:`.stats`), per-DoF
sweeps and correlations (:mod:`.sweep`)."""
