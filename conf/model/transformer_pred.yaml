# The paper's Transformer with the paper's sizes for its pred row (Shi et al. 2022, Table I): chosen by
# +experiment=window_pred and paper_pred_*. The keys are model=transformer's (conf/model/transformer.yaml).
defaults:
  - transformer
  - _self_
'N': 4
h_enc: 1
h_dec: 4
