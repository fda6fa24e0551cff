# Leave-one-user-out: test on every trial of user `fold`, train on the other users' trials.
name: louo
fold: B
val_frac: 0.1                # fraction of the training users' trials held out (whole trials) for validation
