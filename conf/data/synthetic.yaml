# The embedded synthetic JIGSAWS (surgformer/data/synthetic.py): generated once into the cache, then read by
# the same reader as the real data. 8 users B..I x 5 trials, Suturing-like gestures.
source: synthetic            # synthetic | jigsaws (data=jigsaws: a real copy at data.root)
root: null                   # null = synthetic; set a folder to read a real JIGSAWS copy (see data=jigsaws)
task: Suturing               # Suturing | Knot_Tying | Needle_Passing | any task folder in the JIGSAWS layout
arm: mtm                     # mtm (columns 1-38) | psm (columns 39-76); trajectories are this arm's tooltips
features: group              # group: the 38 columns of data.arm | dipietro: its tooltip positions, linear
                             # velocities and gripper angles (14; DiPietro et al. 2016) | both: all 76 columns |
                             # a list of kinds (pos, rot, vel, angvel, grip) and channels, e.g. [pos, vel, force]
bodies: null                 # which bodies' features (glob patterns, e.g. [left_*, right_*]); null: data.arm's
                             # two manipulators (both: all four; a table of your own bodies: all of them)
track: null                  # the two bodies (left, right tool) whose positions traj_pred predicts; null: data.arm's
hz: 30                       # set by the task; must divide 30
t_obs: 1.0                   # seconds
t_pred: 1.0                  # seconds
batch_size: 64               # windows per batch (window models)
trials_per_batch: 4          # whole trials per batch (whole-trial models)
crop_s: null                 # whole-trial models: train on random crops of this many seconds (null: whole trials)
pool: []                     # other tasks whose training users' trials train too, e.g. [Needle_Passing] (the test
                             # user's trials of every task stay out; validation and selection: data.task's only)
pool_mode: joint             # joint: one training on the pooled trials | finetune: the last finetune_frac of the
finetune_frac: 0.3           # epochs train on data.task's trials alone
task_input: false            # with data.pool: a task indicator per frame (one column per task)
augment:                     # whole-trial models, training only: a new surgeon's style (0: off)
  rotate_deg: 0.0            # workspace turned about the camera's z axis by up to this many degrees
  scale: 0.0                 # positions and linear velocities scaled by U(1-s, 1+s)
  time_warp: 0.0             # the trial replayed U(1-w, 1+w) times as fast
num_workers: 0
cache_dir: null              # parsed cache; null = $SURGFORMER_CACHE or ~/.cache/surgformer
use_cache: true
max_bad_fraction: 0.05       # a trial with more unusable kinematics rows than this is skipped
synthetic:
  seed: 0
  users: BCDEFGHI            # one letter a surgeon
  trials_per_user: 5
  max_seconds: 30.0
