"""Where the frame time goes inside onnxruntime, and how far this CPU allows it to go.

Integrates depth frames (Redwood when given or present, else the simulated sequence of `nbx-edge
bench`) into one Edge with 1 ORT thread, the crop lanes off, and records every
InferenceSession.run: calls, CPU time of the calling thread (onnxruntime runs a 1-thread session
there, so the figures hold on a busy machine too), and multiply-accumulates per frame (MACs of every Conv /
MatMul / Gemm node, from ONNX shape inference at the call's input shapes). In the same run it
measures onnxruntime's own GEMM rate on this CPU (1 thread, thread CPU time): fp32 MatMul and u8s8 MatMulInteger
(the kernel under the INT8 convolutions) at large shapes, best of several runs.

The compute floor: every INT8 and fp32 MAC of a frame at those peak rates, plus the CPU time
outside onnxruntime as measured, spread over all cores with no loss, gives `ceiling_fps` (an upper
bound: no kernel beats its GEMM peak, no core idles); `ceiling_fps_kernels_only` leaves out the
time outside onnxruntime. The same per bench stage (`nbx-edge bench`'s encode = sample + bin +
allocate + encode, decode = fuse + decode; sessions encoder_* vs fusion/decoder*) gives
`ceiling_encode_fps` and `ceiling_decode_voxels_per_s`; their time outside onnxruntime comes from
Edge's stage clocks (wall time), so run these on an idle machine. Prints JSON:

    .venv/bin/python tools/profile_sessions.py --data ../shared/data/redwood_apartment_13k --frames 30
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

CONV_OPS = ("Conv", "QLinearConv", "ConvInteger")
MATMUL_OPS = ("MatMul", "Gemm", "MatMulInteger", "QLinearMatMul", "FusedMatMul")


def count_macs(model, input_shapes: dict[str, tuple]) -> int:
    """Multiply-accumulates of one run of an ONNX model (path or ModelProto) at concrete input
    shapes {name: shape}: Conv-type nodes prod(output) * prod(weight[1:]), MatMul-type prod(output) * K."""
    import onnx
    from onnx import shape_inference

    m = onnx.ModelProto()
    m.CopyFrom(model if isinstance(model, onnx.ModelProto) else onnx.load(str(model)))
    for inp in m.graph.input:
        if inp.name in input_shapes:
            for dim, size in zip(inp.type.tensor_type.shape.dim, input_shapes[inp.name]):
                dim.ClearField("dim_param")
                dim.dim_value = int(size)
    del m.graph.value_info[:]
    m = shape_inference.infer_shapes(m, data_prop=True)
    shape = {t.name: list(t.dims) for t in m.graph.initializer}
    for vi in list(m.graph.input) + list(m.graph.value_info) + list(m.graph.output):
        shape[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    macs = 0
    for node in m.graph.node:
        if node.op_type not in CONV_OPS + MATMUL_OPS:
            continue
        out = shape[node.output[0]]
        if node.op_type in CONV_OPS:
            w = shape[node.input[3 if node.op_type == "QLinearConv" else 1]]
            k = int(np.prod(w[1:]))
        else:
            a = shape[node.input[0]]
            trans_a = node.op_type == "Gemm" and any(at.name == "transA" and at.i for at in node.attribute)
            k = a[0] if trans_a else a[-1]
        if not out or 0 in out or k == 0:
            raise ValueError(f"{node.name or node.op_type}: shape inference left an unknown dimension")
        macs += int(np.prod(out)) * k
    return macs


class SessionRecorder:
    """Patches onnxruntime.InferenceSession.run: calls and input shapes per model file, and the calling
    thread's CPU seconds in run (all of a session's work when it runs on 1 intra-op thread)."""

    def __init__(self):
        import onnxruntime as ort

        self._ort, self._run = ort, ort.InferenceSession.run
        self.calls = collections.Counter()      # (model path, ((input, shape), ...)) -> calls
        self.seconds = collections.Counter()    # model path -> thread CPU seconds in run
        recorder = self

        def run(session, output_names, feeds, *args, **kwargs):
            t0 = time.thread_time()
            try:
                return recorder._run(session, output_names, feeds, *args, **kwargs)
            finally:
                path = session._model_path
                recorder.seconds[path] += time.thread_time() - t0
                recorder.calls[(path, tuple((k, tuple(np.shape(v))) for k, v in sorted(feeds.items())))] += 1

        ort.InferenceSession.run = run

    def clear(self):
        self.calls.clear()
        self.seconds.clear()

    def close(self):
        self._ort.InferenceSession.run = self._run


def peak_gmac_per_s(precision: str, m: int = 4096, k: int = 1024, n: int = 256, repeats: int = 7) -> float:
    """Best GMAC/s (thread CPU time) of one [m,k] x [k,n] GEMM in onnxruntime, 1 thread: fp32 MatMul or
    u8s8 MatMulInteger."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    if precision == "fp32":
        a, b, op, out_type = rng.standard_normal((m, k), np.float32), rng.standard_normal((k, n), np.float32), \
            "MatMul", TensorProto.FLOAT
    elif precision == "int8":
        a = rng.integers(0, 256, (m, k), dtype=np.uint8)
        b = rng.integers(-128, 128, (k, n), dtype=np.int8)
        op, out_type = "MatMulInteger", TensorProto.INT32
    else:
        raise ValueError(f"precision must be 'fp32' or 'int8', got {precision!r}")
    graph = helper.make_graph(
        [helper.make_node(op, ["a", "b"], ["y"])], "gemm",
        [helper.make_tensor_value_info("a", helper.np_dtype_to_tensor_dtype(a.dtype), [m, k])],
        [helper.make_tensor_value_info("y", out_type, [m, n])], [numpy_helper.from_array(b, "b")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    sess.run(None, {"a": a})
    best = np.inf
    for _ in range(repeats):
        t0 = time.thread_time()
        sess.run(None, {"a": a})
        best = min(best, time.thread_time() - t0)
    return m * k * n / best / 1e9


def profile(data: str | None, frames: int) -> dict:
    """Per-session calls, MACs, time and rate over `frames` frames (after one warm-up frame), the
    same run's peak GEMM rates, and the compute floor (module docstring)."""
    from nbx_edge import Edge, EdgeConfig
    from nbx_edge.bench import DECODE_STAGES, ENCODE_STAGES, load_frames, machine

    desc, cfg_kw, intr, fr = load_frames(data, frames + 1)
    if len(fr) < 2:
        raise SystemExit("need at least 2 frames (one warms up)")
    rec = SessionRecorder()
    try:
        edge = Edge(EdgeConfig(inference_threads=1, **cfg_kw))
        edge.integrate(*fr[0][:2], intr)
        edge.flush()
        rec.clear()
        stage0 = dict(edge.stats()["stage_ms_total"])
        encoded = decoded = 0
        cpu0, t0 = time.process_time(), time.perf_counter()
        for depth, T, stamp in fr[1:]:
            r = edge.integrate(depth, T, intr, stamp=stamp)
            encoded, decoded = encoded + r["voxels_encoded"], decoded + r["voxels_decoded"]
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    finally:
        rec.close()
    n = len(fr) - 1
    import onnx

    sessions = collections.defaultdict(lambda: {"calls": 0, "macs": 0})
    graphs = {path: onnx.load(path) for path in {path for path, _ in rec.calls}}  # each file read once
    for (path, shapes), calls in rec.calls.items():
        s = sessions[path]
        s["calls"] += calls
        s["macs"] += calls * count_macs(graphs[path], dict(shapes))
    peak = {p: peak_gmac_per_s(p) for p in ("int8", "fp32")}
    stage_ms = {k: (v - stage0.get(k, 0.0)) / n for k, v in edge.stats()["stage_ms_total"].items()}
    rows, ort_s = {}, 0.0
    gmac = {st: collections.Counter() for st in ("encode", "decode")}
    stage_ort_s = collections.Counter()
    for path, s in sorted(sessions.items(), key=lambda kv: -rec.seconds[kv[0]]):
        name = Path(path).name
        precision = "int8" if ".int8." in name else "fp32"
        stage = "encode" if name.startswith("encoder") else "decode"
        sec = rec.seconds[path]
        ort_s += sec
        stage_ort_s[stage] += sec / n
        gmac[stage][precision] += s["macs"] / n / 1e9
        rows[name] = {"stage": stage, "precision": precision, "calls_per_frame": round(s["calls"] / n, 2),
                      "gmac_per_frame": round(s["macs"] / n / 1e9, 4), "cpu_ms_per_frame": round(sec / n * 1e3, 2),
                      "gmac_per_s": round(s["macs"] / sec / 1e9, 1) if sec > 0 else None}
    cores = os.cpu_count() or 1
    at_peak = {st: sum(g[p] / peak[p] for p in g) for st, g in gmac.items()}   # core-seconds per frame
    stages = {}
    for st, names in (("encode", ENCODE_STAGES), ("decode", DECODE_STAGES)):
        ms = sum(stage_ms.get(k, 0.0) for k in names)
        other_s = max(ms / 1e3 - stage_ort_s[st], 0.0)
        stages[st] = {"bench_stages": list(names), "ms_per_frame_1thread": round(ms, 1),
                      "ort_cpu_ms_per_frame": round(stage_ort_s[st] * 1e3, 1),
                      "other_ms_per_frame": round(other_s * 1e3, 1),
                      "gmac_per_frame": {p: round(v, 3) for p, v in sorted(gmac[st].items())},
                      "floor_core_ms_per_frame": round((at_peak[st] + other_s) * 1e3, 1)}
    kernel_floor_s = sum(at_peak.values())
    other_cpu_s = max(cpu - ort_s, 0.0) / n
    return {
        "data": desc, "frames": n, "ort_threads": 1,
        "voxels_encoded_per_frame": round(encoded / n, 2), "voxels_decoded_per_frame": round(decoded / n, 2),
        "wall_ms_per_frame": round(wall / n * 1e3, 1), "cpu_ms_per_frame": round(cpu / n * 1e3, 1),
        "ort_cpu_ms_per_frame": round(ort_s / n * 1e3, 1), "other_cpu_ms_per_frame": round(other_cpu_s * 1e3, 1),
        "gmac_per_frame": {p: round(sum(g[p] for g in gmac.values()), 3) for p in ("fp32", "int8")},
        "peak_gemm_gmac_per_s_1thread": {p: round(v, 1) for p, v in peak.items()},
        "stages": stages,
        "sessions": rows,
        "floor": {"cores": cores,
                  "kernel_core_ms_per_frame_at_peak": round(kernel_floor_s * 1e3, 1),
                  "ceiling_fps": round(cores / (kernel_floor_s + other_cpu_s), 2),
                  "ceiling_fps_kernels_only": round(cores / kernel_floor_s, 2),
                  "ceiling_encode_fps": round(cores * 1e3 / stages["encode"]["floor_core_ms_per_frame"], 1),
                  "ceiling_decode_voxels_per_s": round(decoded / n * cores * 1e3
                                                       / stages["decode"]["floor_core_ms_per_frame"], 1)},
        "machine": machine(),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="Redwood-style folder, or 'sim' (default: Redwood when present)")
    ap.add_argument("--frames", type=int, default=20, help="frames profiled (after one warm-up frame)")
    args = ap.parse_args(argv)
    out = profile(args.data, args.frames)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
