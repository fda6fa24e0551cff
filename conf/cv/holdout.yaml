# The paper's grid-search split: shuffled 70/30 split of windows over all trials. Optimistic (overlapping
# stride-1 windows on both sides): never report it as a generalisation figure; LOUO is.
name: holdout
train_frac: 0.7
val_frac: 0.1                # of the training windows
