# Bidirectional LSTM baseline (DiPietro et al. 2016): as model=lstm, reading each window both ways (offline
# within the window: a frame's label may use the window's later frames).
name: bilstm
hidden: 64
layers: 1
dropout: 0.1
