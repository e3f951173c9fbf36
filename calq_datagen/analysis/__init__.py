"""Analysis of datasets and labels: shard statistics and histograms (:mod:`.stats`), per-DoF
sweeps (:mod:`.sweep` computes, :mod:`.sweep_io` writes the CSV and figures) and rank
correlations of CSV columns (:mod:`.correlation`)."""
