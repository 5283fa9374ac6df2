# As early_stopping, but every Q_{i+1} starts from a fresh initialisation.
defaults:
  - early_stopping
  - _self_
warm_start: false  # re-initialise before every fit
