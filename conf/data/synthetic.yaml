# The embedded synthetic JIGSAWS (surgformer/data/synthetic.py): generated once into the cache, then read by
# the same reader as the real data. 8 users B..I x 5 trials, Suturing-like gestures.
root: null                   # null = synthetic; set a folder to read a real JIGSAWS copy (see data=jigsaws)
task: Suturing               # Suturing | Knot_Tying | Needle_Passing | any task folder in the JIGSAWS layout
arm: mtm                     # mtm (columns 1-38) | psm (columns 39-76)
hz: 30                       # set by the task; must divide 30
t_obs: 1.0                   # seconds
t_pred: 1.0                  # seconds
batch_size: 64
num_workers: 0
cache_dir: null              # parsed cache; null = $SURGFORMER_CACHE or ~/.cache/surgformer
use_cache: true
max_bad_fraction: 0.05       # a trial with more unusable kinematics rows than this is skipped
synthetic:
  seed: 0
  users: BCDEFGHI            # one letter a surgeon
  trials_per_user: 5
  max_seconds: 30.0
