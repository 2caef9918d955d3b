"""ONNX Runtime against torch for the bundled U-Net (docs/BENCHMARKS.md).

    pip install onnx onnxruntime   # not dependencies of aid: only this check needs them
    python docs/onnx_check.py [checkpoints/aid]

One thread each, as the bench runs. For each batch size (the candidate count of a decision)
it prints the best of 3 rounds of 30 calls, in ms, for: the planner's traced torch module
with default convolutions, the same with oneDNN convolutions (what the planner uses from 8
candidates on), and ONNX Runtime with all graph optimisations; and the largest difference
between ONNX Runtime's output and torch's.
"""

from __future__ import annotations

import io
import sys
import time
import warnings

import numpy as np
import torch

from agent_node.policy.checkpoint import load_checkpoint


def best_ms(fn, rounds: int = 3, calls: int = 30) -> float:
    times = []
    for _ in range(rounds):
        for _ in range(3):
            fn()
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t) / calls * 1e3)
    return min(times)


def main(path: str = "checkpoints/aid") -> None:
    import onnxruntime as ort

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    policy = load_checkpoint(path)
    unet, cond_dim = policy.denoiser.eval(), policy.config.cond_dim

    def inputs(batch: int):
        g = torch.Generator().manual_seed(batch)
        return (torch.randn(batch, unet.horizon, unet.action_dim, generator=g),
                torch.full((batch,), 5, dtype=torch.long),
                torch.randn(batch, cond_dim, generator=g))

    model = io.BytesIO()
    torch.onnx.export(unet, inputs(8), model, dynamo=False, input_names=["x", "k", "c"],
                      output_names=["eps"], dynamic_axes={n: {0: "B"} for n in "xkc"})
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(model.getvalue(), options,
                                   providers=["CPUExecutionProvider"])
    print(f"{'batch':>5} {'torch':>8} {'oneDNN':>8} {'ORT':>8}  max |ORT - torch|")
    for batch in (5, 16, 32, 64):
        x, k, c = inputs(batch)
        feeds = {"x": x.numpy(), "k": k.numpy(), "c": c.numpy()}
        with torch.inference_mode():
            traced = torch.jit.freeze(torch.jit.trace(unet, (x, k, c)))
            reference = traced(x, k, c).numpy()
            ms = {}
            for onednn in (False, True):
                with torch.backends.mkldnn.flags(enabled=onednn):
                    ms[onednn] = best_ms(lambda: traced(x, k, c))  # noqa: B023 (called here)
        ort_ms = best_ms(lambda: session.run(None, feeds))  # noqa: B023
        gap = float(np.abs(session.run(None, feeds)[0] - reference).max())
        print(f"{batch:>5} {ms[False]:8.2f} {ms[True]:8.2f} {ort_ms:8.2f}  {gap:.1e}", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
