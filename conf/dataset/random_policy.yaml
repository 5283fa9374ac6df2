# Offline dataset: transitions of a uniformly random policy on the environment (gymnasium.make(id)).
name: random_policy  # the source: transitions collected with a random policy
size: 20000  # number of transitions
seed: 0  # dataset seed, fixed across run seeds
cache_dir: ${project_root:}/data/cache  # where the collected dataset is cached (checked by metadata and checksum)
