# Forward LSTM baseline (DiPietro et al. 2016; surgformer/models/lstm.py). Recognition: a tagger from the
# kinematics alone; prediction: reads [kinematics, current gestures], its last state predicts the future.
# The task's N/h_enc/h_dec keys are Transformer keys and are ignored here.
name: lstm
hidden: 64
layers: 1
dropout: 0.1
