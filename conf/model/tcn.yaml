# Encoder-decoder TCN baseline (Lea et al. 2016; surgformer/models/tcn.py): conv + max-pool levels, then
# upsampling + conv levels, over each window (non-causal within the window).
name: tcn
channels: 64
levels: 2
kernel: 9
dropout: 0.1
