# Leave-one-user-out: test on every trial of user `fold`, train on the other users' trials.
name: louo
fold: B
by: user                     # what a fold leaves out: user, or a file-name field (data.table.pattern's named
                             # group, e.g. condition): every recording with that value
val_frac: 0.1                # fraction of the training users' trials held out (whole trials) for validation
