"""One run's machinery, outside the run identity: the typed config, the runner (claim, build,
loop, log) and the tracking store. Editing these modules keeps every finished run's key."""
