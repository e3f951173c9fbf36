"""Analysis of datasets and labels: shard statistics and histograms of every label
(:mod:`.stats`), one sample as a picture (:mod:`.sample_view`), the leak audit (:mod:`.audit`
computes, :mod:`.audit_models` fits the nuisance-only regressors, :mod:`.audit_io` prints and
plots), per-DoF sweeps (:mod:`.sweep` computes, :mod:`.sweep_io` writes the CSV and figures) and
rank correlations of CSV columns (:mod:`.correlation`)."""
