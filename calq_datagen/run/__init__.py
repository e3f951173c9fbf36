"""The generator's run: the pipeline config (``config``), the plan and seeding (``plan``), the
source's frames (``frames``), one shard task (``worker``), output and resume (``output``), the
joblib / Dask backends (``backends``); :func:`calq_datagen.run.generate.generate` is the entry
point."""
