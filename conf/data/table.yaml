# Recordings in another layout (surgformer/data/table.py; docs/data.md): a folder of CSV or Parquet files with a
# header, one recording each, resampled from their timestamps to 30 Hz and JIGSAWS's 76 columns.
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
  labels: .labels.csv        # segment labels beside each recording, <name><labels>: start,end,gesture
                             # (times in time_unit, end exclusive; G3 or 3); null: every recording unlabelled
  max_gap_s: 0.5             # a longer gap between samples is reported (and interpolated across)
  columns:                   # per manipulator: pos [x, y, z] (m); rot (9 matrix entries) or quat [x, y, z, w];
                             # vel, angvel (derived when null); grip (0 when null). null: not recorded
    mtm_left: {pos: [mtm_left_x, mtm_left_y, mtm_left_z], quat: [mtm_left_qx, mtm_left_qy, mtm_left_qz, mtm_left_qw],
               vel: [mtm_left_vx, mtm_left_vy, mtm_left_vz], angvel: [mtm_left_wx, mtm_left_wy, mtm_left_wz],
               grip: mtm_left_grip}
    mtm_right: {pos: [mtm_right_x, mtm_right_y, mtm_right_z],
                quat: [mtm_right_qx, mtm_right_qy, mtm_right_qz, mtm_right_qw],
                vel: [mtm_right_vx, mtm_right_vy, mtm_right_vz], angvel: [mtm_right_wx, mtm_right_wy, mtm_right_wz],
                grip: mtm_right_grip}
    psm_left: {pos: [psm_left_x, psm_left_y, psm_left_z], quat: [psm_left_qx, psm_left_qy, psm_left_qz, psm_left_qw],
               vel: [psm_left_vx, psm_left_vy, psm_left_vz], angvel: [psm_left_wx, psm_left_wy, psm_left_wz],
               grip: psm_left_grip}
    psm_right: {pos: [psm_right_x, psm_right_y, psm_right_z],
                quat: [psm_right_qx, psm_right_qy, psm_right_qz, psm_right_qw],
                vel: [psm_right_vx, psm_right_vy, psm_right_vz], angvel: [psm_right_wx, psm_right_wy, psm_right_wz],
                grip: psm_right_grip}
