"""The benchmark's call counter: the call floor it sets streaming against counts what a streamed step runs."""

import numpy as np

from surgformer.bench_streaming import calls_per_output
from surgformer.regimes import make_module
from surgformer.stream import Streamer


def test_the_call_counter_sees_every_product_of_the_scripted_streaming_step():
    stages, layers = 2, 3
    m = make_module("gesture_recog", model={"name": "mstcn", "causal": True, "stages": stages, "layers": layers,
                                            "width": 8, "dropout": 0.0}, hz=10, arm="psm").eval()
    s = Streamer(m)
    frames = np.random.default_rng(0).normal(size=(12, m.inputs.layout.width))
    # per layer a dilated convolution and a 1x1 mix, per stage its input and output products
    c = calls_per_output(lambda i, f: s.step(f), frames, 1)  # frame 1 gives none at 10 Hz, frame 3 the next
    assert c.products == stages * (2 * layers + 2)
    assert c.all > c.products + 3 * stages * layers  # and the buffers' write, read and the ReLU of each layer
    s2 = Streamer(make_module("gesture_recog", model={"name": "mstcn", "causal": True, "stages": stages,
                                                       "layers": layers + 1, "width": 8, "dropout": 0.0},
                              hz=10, arm="psm").eval())
    assert calls_per_output(lambda i, f: s2.step(f), frames, 0).products == c.products + 2 * stages
