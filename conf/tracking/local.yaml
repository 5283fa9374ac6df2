# MLflow tracking store.
uri: null  # null: $MLFLOW_TRACKING_URI if set, else sqlite:///<project>/mlflow.db (artifacts in <project>/mlartifacts)
experiment: qmax-${env.name}  # MLflow experiment name (one per environment)
claim_settle_s: 3.0  # on a server: a new claim is decided this many seconds after it is written (launches of one config at the same instant: one wins); SQLite locks instead
