# MLflow tracking store.
uri: null  # null: $MLFLOW_TRACKING_URI if set, else sqlite:///<project>/mlflow.db (artifacts in <project>/mlartifacts)
experiment: qmax-${env.name}  # MLflow experiment name (one per environment)
