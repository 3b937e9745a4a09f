#!/usr/bin/env python3
"""Time onnxruntime on exported actors, one thread, as the server and the
Python reference run them: best of three runs of 1000 calls (200 at batch 64)
per batch size, and the graph's node count.

    ort_calls.py docs/table1/models/td3oe_dwa_seed1.onnx runs/x/model.onnx
"""
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort


def main():
    for path in sys.argv[1:]:
        nodes = len(onnx.load(path).graph.node)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        s = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        dim = s.get_inputs()[0].shape[1]
        for batch in (1, 16, 64):
            x = np.random.default_rng(1).random((batch, dim), dtype=np.float32)
            calls = 1000 if batch < 64 else 200
            for _ in range(50):
                s.run(None, {"obs": x})
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                for _ in range(calls):
                    s.run(None, {"obs": x})
                best = min(best, (time.perf_counter() - t) / calls)
            print(f"{path} ({nodes} nodes) batch {batch}: {1e6 * best:.1f} us per call, "
                  f"{1e6 * best / batch:.1f} us per observation")


if __name__ == "__main__":
    main()
