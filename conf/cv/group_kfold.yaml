# K folds over the users: the users (sorted by name) dealt round robin into k groups; fold `fold` (1..k) tests
# one group's recordings and trains on the others'.   python train.py -m cv=group_kfold cv.k=5 sweep=folds
name: group_kfold
k: 5
fold: 1
by: user                     # what a fold leaves out: user, or a file-name field (data.table.pattern's named
                             # group, e.g. condition): every recording with that value
val_frac: 0.1                # fraction of the training users' trials held out (whole trials) for validation
