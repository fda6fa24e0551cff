# The paper's Transformer encoder layers over whole trials (surgformer/models/long_transformer.py), ALiBi
# positions (any trial length). causal=true: online, each frame attends to the last window_s seconds (keys and
# values cached when streaming); false: offline, over window_s seconds centred on each frame (window_s=null:
# full attention over the trial).
name: long_transformer
causal: true
lookahead_s: 0.0             # online (causal) only: each frame's label L seconds late, from the frames up to t + L
                             # (0: online; null: offline, as causal=false; surgformer/models/lookahead.py)
window_s: 30.0               # seconds of attention: online the last window_s, offline window_s centred on the frame;
                             # null: the whole trial (so far). Streaming needs a number
N: 2                         # layers
heads: 2
d_model: 64                  # null: no input projection, the width is the number of input features (the paper)
d_ff: 256
dropout: 0.1
