# MS-TCN over whole trials (Farha & Gall 2019; surgformer/models/mstcn.py): a prediction stage and refinement
# stages of dilated residual convolutions, trained with cross-entropy plus the truncated smoothing loss
# (recognition: task.options.smoothing). causal=true: online (left padding only: the output at frame t uses
# frames up to t; streams with ring buffers); false: offline (the whole trial).
name: mstcn
causal: true
lookahead_s: 0.0             # online (causal) only: each frame's label L seconds late, from the frames up to t + L
                             # (0: online; null: offline, as causal=false; surgformer/models/lookahead.py)
stages: 4                    # 1 prediction stage + 3 refinement stages
layers: 10                   # dilated residual layers per stage (dilation 1, 2, ..., 512)
width: 64                    # feature maps
dropout: 0.5
