#!/usr/bin/env python3
"""Peer timings of the ResNet-34 backbone at 256x256 (issue 17).

ONNX Runtime fp32, PyTorch eager fp32, and PyTorch bf16 autocast with
channels-last (oneDNN; AMX where the CPU has it), at batch 1 and 8, with
the same thread count as `fusionloc model bench` (2 here). Random weights:
speed does not depend on the values. Prints one line per configuration
(median ms per sample over --iters timed runs after 2 warm-ups) and a JSON
summary.

Setup (a venv outside the repo; PyPI's torch pulls CUDA wheels, ~5 GB):
    python3 -m venv /tmp/peers-venv
    /tmp/peers-venv/bin/pip install torch torchvision onnxruntime onnx
Run:
    /tmp/peers-venv/bin/python benches/peers/resnet34.py --threads 2 --iters 7
"""
import argparse
import json
import os
import statistics
import tempfile
import time


def timed(fn, iters):
    fn()
    fn()
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts), min(ts), max(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=7)
    ap.add_argument("--batch", default="1,8")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--only", default="ort,torch,torch_bf16")
    a = ap.parse_args()
    import torch
    import torchvision

    torch.set_num_threads(a.threads)
    only = set(a.only.split(","))
    batches = [int(b) for b in a.batch.split(",")]
    # the backbone FusionLoc uses: ResNet-34 without the classifier (GAP output)
    net = torchvision.models.resnet34()
    net.fc = torch.nn.Identity()
    net.eval()
    results = []

    def report(name, b, med, lo, hi):
        print(f"{name:<28} batch {b}: {med / b:7.2f} ms/sample "
              f"({med:.1f} ms/batch median, min {lo:.1f}, max {hi:.1f})", flush=True)
        results.append({"peer": name, "batch": b, "ms_per_sample": med / b, "ms_per_batch": med})

    if "ort" in only:
        import onnxruntime as ort

        path = os.path.join(tempfile.mkdtemp(), "resnet34.onnx")
        x = torch.randn(1, 3, a.size, a.size)
        torch.onnx.export(net, x, path, input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "b"}, "y": {0: "b"}}, opset_version=17,
                          dynamo=False)
        so = ort.SessionOptions()
        so.intra_op_num_threads = a.threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        for b in batches:
            xb = torch.randn(b, 3, a.size, a.size).numpy()
            med, lo, hi = timed(lambda: sess.run(None, {"x": xb}), a.iters)
            report(f"onnxruntime {ort.__version__} fp32", b, med, lo, hi)
    with torch.inference_mode():
        if "torch" in only:
            for b in batches:
                xb = torch.randn(b, 3, a.size, a.size)
                med, lo, hi = timed(lambda: net(xb), a.iters)
                report(f"pytorch {torch.__version__.split('+')[0]} eager fp32", b, med, lo, hi)
        if "torch_bf16" in only:
            cl = net.to(memory_format=torch.channels_last)
            for b in batches:
                xb = torch.randn(b, 3, a.size, a.size).to(memory_format=torch.channels_last)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    med, lo, hi = timed(lambda: cl(xb), a.iters)
                report(f"pytorch {torch.__version__.split('+')[0]} bf16 autocast CL", b, med, lo, hi)
    print(json.dumps({"threads": a.threads, "size": a.size, "results": results}))


if __name__ == "__main__":
    main()
