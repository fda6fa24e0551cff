# A JIGSAWS copy in the release's layout: python train.py data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
defaults:
  - synthetic
source: jigsaws
root: null                   # required: the folder holding <Task>/kinematics and <Task>/transcriptions
task: Suturing
