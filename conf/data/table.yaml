# Recordings in another layout (surgformer/data/table.py; docs/data.md): a folder of CSV or Parquet files with a
# header, one recording each, resampled from their timestamps (or data.table.hz) to 30 Hz, 19 columns a body.
#   python train.py data=table data.root=/path/to/recordings data.task=MyTask data.arm=psm
# The column map below reads what `python -m surgformer.data --write-table DIR` writes (the synthetic set at
# 100 Hz with quaternions); for your own files name your columns, and set a manipulator you did not record to null.
defaults:
  - synthetic
source: table
root: null                   # required: the folder of recordings
task: Recordings             # a name for them (reports, checkpoints)
table:
  files: "*.csv"             # which files of data.root are recordings (*.parquet: Parquet, needs pyarrow)
  time: time                 # the timestamp column
  time_unit: s               # s | ms | us | ns
  user: null                 # a column naming the surgeon; null: the file name's (?P<user>...) in pattern
  pattern: (?P<user>[A-Za-z]+)(?P<trial>\d+)$   # searched in the file name (no suffix): user and trial number
  labels: .labels.csv        # segment labels beside each recording, <name><labels>: start,end,gesture (CSV or
                             # whitespace); null: every recording unlabelled
  max_gap_s: 0.5             # a longer gap between samples is reported (and interpolated across)
  gestures: null             # the dataset's label names in class order ([reach, grasp, ...]: classes 1, 2, ...);
                             # auto: the label tables' own, natural order; null: JIGSAWS's G1..G15 (or 1..15)
  background: null           # the label that means no gesture (G0, idle): class 0, like unlabelled frames
  label_frames: null         # label tables in frame numbers (start end label) of this base, 0 or 1, at data.table.hz;
                             # null: times in time_unit
  label_end: exclusive       # a segment's end frame or time: exclusive | inclusive
  euler: xyz                 # Euler angle columns (a body's `euler: [a, b, c]`): the axes in order, lowercase about
                             # the fixed axes, uppercase about the moving ones (scipy's names: xyz, ZYX, ...)
  euler_unit: deg            # deg | rad
  hz: null                   # recordings without a time column: their sampling rate (row k at k / hz s)
  columns: synthetic         # the column map: a preset (synthetic: what --write-table writes) or your own map, which
                             # replaces it whole. Bodies of any name (JIGSAWS's manipulators, your sensors), each:
                             # pos [x, y, z] (m); rot (9 matrix entries), quat [x, y, z, w] or euler [3 angles];
                             # vel, angvel (derived when left out); grip (0 when left out) (docs/data.md)
  channels: null             # named scalar channels, each one column: {force: f_N, pedal: clutch}
