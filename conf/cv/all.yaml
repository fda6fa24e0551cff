# Every labelled trial trains (less the validation trials): a model for use on new recordings, not for a table
# (no test user, no test metric). +experiment=final chooses it.
name: all
val_frac: 0.1                # whole trials held out for validation (best.ckpt, test_ckpt=best); 0: train on all
