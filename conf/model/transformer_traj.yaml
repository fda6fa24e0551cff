# The paper's Transformer with the paper's sizes for its traj row (Shi et al. 2022, Table I): chosen by
# +experiment=window_traj and paper_traj_*. The keys are model=transformer's (conf/model/transformer.yaml).
defaults:
  - transformer
  - _self_
'N': 1
h_enc: 6
h_dec: 11
