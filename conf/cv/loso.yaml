# Leave-one-supertrial-out (JIGSAWS' "SuperTrialOut"): test on trial number `fold` of every user, train on the
# other trials. The surgeons are seen in training; the test trials are not (no window of them is trained on).
name: loso
fold: 1
val_frac: 0.1                # fraction of the training trials held out (whole trials) for validation
