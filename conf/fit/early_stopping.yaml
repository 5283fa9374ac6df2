# Supervised regression of Q on the targets, with early stopping on a validation part.
batch_size: 100  # mini-batch size
val_fraction: 0.3  # validation share of the dataset (70/30 split, drawn once per run from the seed)
patience: 50  # stop when the validation MSE has not improved for this many epochs
max_epochs: 1000  # epoch cap of one fit
warm_start: true  # start Q_{i+1} from Q_i (false: re-initialise every iteration)
