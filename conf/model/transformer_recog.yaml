# The paper's Transformer with the paper's sizes for its recog row (Shi et al. 2022, Table I): chosen by
# +experiment=window_recog and paper_recog_*. The keys are model=transformer's (conf/model/transformer.yaml).
defaults:
  - transformer
  - _self_
'N': 1
h_enc: 1
h_dec: 1
