# A shared MLflow server (start one with `mlflow server`); use for many parallel or cluster jobs.
uri: http://127.0.0.1:5000  # tracking server address
experiment: qmax-${env.name}  # MLflow experiment name (one per environment)
claim_settle_s: 3.0  # on a server: a new claim is decided this many seconds after it is written (launches of one config at the same instant: one wins); SQLite locks instead
