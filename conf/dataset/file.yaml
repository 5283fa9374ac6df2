# A user's own logged transitions from an .npz file (schema: README "Your own data", qmax.data.user_data):
# s_t (N, d), a_t (N,) int in [0, A), r_t (N,), s_tp1 (N, d), terminal_t (N,) bool, optional
# episode_start (N,) bool. Checked before any run or cache exists.
name: file  # the source: a user's .npz file
path: null  # the .npz file (required: dataset.path=...)
size: null  # use at most this many transitions, the first ones (null: all)
n_actions: null  # env=none only: the action count A (null: max(a_t) + 1)
cache_dir: ${project_root:}/data/cache  # where a learned model fitted on this data is cached
