# Folds as the dataset defines them: for fold `fold`, the recordings (or users) to test listed in a file of
# cv.dir, <fold>/test.txt (and optionally <fold>/val.txt), or JIGSAWS's layout <fold>_Out/itr_1/Test.txt
# (Experimental_setup/<Task>/unBalanced/GestureRecognition/UserOut). surgformer/data/folds.py; docs/data.md.
#   python train.py -m cv=files cv.dir=/path/to/folds sweep=folds
name: files
dir: null                    # required: the folder of folds
fold: 1
val_frac: 0.1                # where a fold lists no validation recordings: this fraction of the training ones
