"""The generator's run: the pipeline config, the plan, the workers, output and resume, and the
joblib / Dask backends (:func:`calq_datagen.run.generate.generate` is the entry point)."""
