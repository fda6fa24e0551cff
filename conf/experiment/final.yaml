# @package _global_
# A model for use on new recordings: trained on every labelled trial (every user, no test user), the task's
# default model and epochs, validation trials as cv.val_frac says; metrics.json says so (`final: true`, validation
# metrics only). Then label recordings with it:
#   python train.py +experiment=final data=jigsaws data.root=/path/to/JIGSAWS data.task=Knot_Tying
#   python -m surgformer.annotate --ckpt <its run folder> --input <kinematics file or folder> --out DIR
defaults:
  - override /cv: all
