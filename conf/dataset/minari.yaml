# A dataset in the local Minari store ($MINARI_DATASETS_PATH, default ~/.minari/datasets), by id;
# observations are the states, discrete actions only. Needs the extra: pip install 'qmax[minari]'.
name: minari  # the source: a local Minari dataset
id: null  # e.g. cartpole/random-v0 (required: dataset.id=...)
size: null  # use at most this many transitions, the first ones (null: all)
n_actions: null  # must match the dataset's Discrete action space when set (env=none)
cache_dir: ${project_root:}/data/cache  # where a learned model fitted on this data is cached
