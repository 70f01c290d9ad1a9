"""Training tasks of `ml.train` (one module per net family), imported lazily by its TASKS."""
