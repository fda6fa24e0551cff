# An LSTM over whole trials (DiPietro et al. 2016; surgformer/models/lstm.py). causal=true: forward LSTM, online
# (streams with its recurrent state); false: bidirectional, offline.
name: trial_lstm
causal: true
lookahead_s: 0.0             # online (causal) only: each frame's label L seconds late, from the frames up to t + L
                             # (0: online; null: offline, as causal=false; surgformer/models/lookahead.py)
hidden: 128
layers: 1
dropout: 0.3
