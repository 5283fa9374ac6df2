"""What connects qmax to other tools, outside the run identity: the exported controller, the
MLflow Model Registry and the peers (another library's algorithms on a run's transitions)."""
