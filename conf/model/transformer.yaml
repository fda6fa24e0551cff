# The paper's Transformer (surgformer/models/transformer.py). d_enc/d_dec/d_out follow from the task.
name: transformer            # transformer | lstm | bilstm | tcn (conf/model/*.yaml; baselines for the gesture tasks)
N: 1                         # encoder and decoder layers (each task sets the paper's value)
h_enc: 1                     # must divide d_enc (38 gestures tasks, 54 trajectory)
h_dec: 1                     # must divide d_dec (16 gesture tasks, 22 trajectory)
d_ff: 512                    # feed-forward width (paper silent)
dropout: 0.1                 # paper silent; Vaswani et al.'s value
causal: true                 # look-ahead mask on the decoder input (paper); false lets prediction tasks'
                             # step j see all (known) decoder inputs. Recognition requires true.
