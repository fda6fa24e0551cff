# An LSTM over whole trials (DiPietro et al. 2016; surgformer/models/lstm.py). causal=true: forward LSTM, online
# (streams with its recurrent state); false: bidirectional, offline.
name: trial_lstm
causal: true
hidden: 128
layers: 1
dropout: 0.3
