# An open-surgery dataset in a layout of its own (docs/data.md's worked example): six electromagnetic sensors,
# three a hand, position + Euler angles, 30 Hz without a time column, one scalar channel, labels in 0-based frame
# numbers with the end included and `idle` for no gesture, the dataset's own folds by participant. Its synthetic
# twin: python -m surgformer.data synthetic --write-table DIR --layout sensors
#   python train.py data=sensors data.root=DIR                       (LOUO over the participants)
#   python train.py -m data=sensors data.root=DIR cv=files cv.dir=DIR/folds sweep=folds
defaults:
  - table
task: Sensors
table:
  files: "*.csv"
  hz: 30                     # no time column: row k at k / 30 s
  pattern: (?P<user>P\d+)_(?P<condition>[a-z]+)(?P<trial>\d+)$   # P016_balloon1: user P016, condition balloon
  labels: .labels.txt        # P016_balloon1.labels.txt: "start end label" rows
  label_frames: 0            # frame numbers counted from 0
  label_end: inclusive       # a segment's end frame is its own
  background: idle           # no gesture: class 0, scored with and without it
  gestures: [reach, position, push, transfer, center, pull, orient, tighten, loosen, drop]
  euler: xyz                 # about the fixed x, then y, then z axes
  euler_unit: deg
  columns:                   # six bodies: pos (m) and Euler angles; velocities derived
    left_wrist:
      pos: [left_wrist_x, left_wrist_y, left_wrist_z]
      euler: [left_wrist_rx, left_wrist_ry, left_wrist_rz]
    left_thumb:
      pos: [left_thumb_x, left_thumb_y, left_thumb_z]
      euler: [left_thumb_rx, left_thumb_ry, left_thumb_rz]
    left_index:
      pos: [left_index_x, left_index_y, left_index_z]
      euler: [left_index_rx, left_index_ry, left_index_rz]
    right_wrist:
      pos: [right_wrist_x, right_wrist_y, right_wrist_z]
      euler: [right_wrist_rx, right_wrist_ry, right_wrist_rz]
    right_thumb:
      pos: [right_thumb_x, right_thumb_y, right_thumb_z]
      euler: [right_thumb_rx, right_thumb_ry, right_thumb_rz]
    right_index:
      pos: [right_index_x, right_index_y, right_index_z]
      euler: [right_index_rx, right_index_ry, right_index_rz]
  channels:
    wrist_gap: wrist_gap     # a scalar channel (m), read with the bodies' features (data.features lists it)
track: [left_index, right_index]   # traj_pred predicts the index fingers' positions
