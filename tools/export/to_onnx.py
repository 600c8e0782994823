"""Official-layout NeuralBlox checkpoints -> the runtime's ONNX model folder (fp32 + static INT8 QDQ).

    python tools/export/to_onnx.py --backbone CKPT --fusion CKPT --out DIR [--calib FRAMES] [--tau-occ 0.05]

Writes encoder_block0..4/encoder_conv24_1,2/encoder/fusion/decoder/decoder_pos/decoder_mlp `.onnx` (fp32)
and `.int8.onnx` (QDQ, calibrated on real crops built from depth frames), the INT8 decoder also cut at
its code-fed GroupNorms (`decoder.int8.part0..3.onnx` and the unpadded `part3.valid`,
tools/export/norm_split.py: the runtime runs those norms in numba), and `manifest.json` (see
nbx_edge/nets.py for the graphs).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

if __package__ in (None, ""):                      # run as a script: make `tools` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from nbx_edge import nets as rt                    # noqa: E402
from tools.export import calib as cb               # noqa: E402

OPSET = 18
CONFIG = {"voxel_size_m": 1.0, "input_size_m": 1.2, "grid": 24, "latent_shape": [128, 6, 6, 6],
          "feature_channels": 32, "pos_encoding_unit_m": 0.02, "query_grid_n": 25,
          "input_sampling": 0.05, "voxel_update_threshold": 0.05, "depth_trunc_m": 3.0,
          "frame": "network frame: y-up world, metres; volumes [C, z, y, x]"}
# Quantized op types per graph: the convolutions (the cost). The PointNet and the decoder MLP stay fp32:
# their 32-wide layers gained nothing measurable from INT8 here (QDQ overhead ~ the GEMM saving) and
# lost accuracy. The decoder's ReLUs fold into its convs (uint8 output clamped at the zero point), so
# that its sub-pixel interleave can move uint8 (_late_dequantize). The sparse 24^3 stage's GEMMs
# (encoder_conv24_*) stay fp32: 14-29x fewer MACs than the dense 24^3 convs on Redwood crops.
QUANT_OPS = {**{g: [] for g in rt.POINTNET_GRAPHS + rt.CONV24_GRAPHS},
             "encoder": ["Conv"], "fusion": ["Conv"], "decoder": ["Conv", "Relu"], "decoder_pos": [], "decoder_mlp": []}
CALIB_PERCENTILE = 99.999


def _files(precision: str) -> dict[str, str]:
    """Graph -> file of a precision; graphs without quantized ops run their fp32 file in both."""
    return {g: g + (".int8.onnx" if precision == "int8" and QUANT_OPS[g] else ".onnx") for g in rt.GRAPHS}


def _export_fp32(encoder, decoder, fusion, out_dir: Path, exact_norm: bool = True, only=None) -> None:
    """`<graph>.onnx` for each graph (or those in `only`); exact_norm=False: the forms that the INT8
    graphs are quantized from (cheaper GroupNorms, the fusion as identity + residual)."""
    import onnx
    import torch

    from tools.export.onnx_graphs import graph_specs

    for name, (module, args, inputs, outputs, dynamic) in graph_specs(encoder, decoder, fusion, exact_norm).items():
        if only is not None and name not in only:
            continue
        path = out_dir / f"{name}.onnx"
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")     # the TorchScript exporter's deprecation notices
            torch.onnx.export(module.eval(), args, str(path), input_names=inputs, output_names=outputs,
                              dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
        model = onnx.load(str(path))
        del model.graph.value_info[:]      # drop the tracer's intermediate shapes (ORT infers its own)
        _merge_slices(model.graph)
        onnx.checker.check_model(model)
        onnx.save(model, str(path))


def pool_before_dequantize(graph) -> int:
    """Q -> DQ -> Relu -> MaxPool becomes Q -> MaxPool (uint8) -> DQ -> Relu: DQ and ReLU are
    non-decreasing, so they commute with the max, the values are the same, and ORT pools the uint8
    tensor (NHWC) and dequantizes 1/8 of it. Returns how many were moved.
    (Folding the ReLU into the conv's output quantization as well was tried: without the ReLU
    the dequantized conv output feeds the GroupNorm's nodes directly and ORT gives each consumer its
    own DequantizeLinear, slower overall.)"""
    nodes = list(graph.node)
    producer = {o: n for n in nodes for o in n.output}
    consumers = {}
    for n in nodes:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    moved = 0
    for mp in [n for n in nodes if n.op_type == "MaxPool"]:
        relu = producer.get(mp.input[0])
        dq = producer.get(relu.input[0]) if relu is not None and relu.op_type == "Relu" else None
        if dq is None or dq.op_type != "DequantizeLinear" or len(mp.output) != 1 \
                or len(consumers[dq.output[0]]) != 1 or len(consumers[relu.output[0]]) != 1:
            continue
        out = mp.output[0]
        mp.input[0] = dq.input[0]
        mp.output[0] = out + "_quantized"
        dq.input[0] = mp.output[0]
        relu.output[0] = out
        for n in (dq, relu):                      # keep the node list topologically sorted
            graph.node.remove(n)
        at = list(graph.node).index(mp) + 1
        graph.node.insert(at, relu)
        graph.node.insert(at, dq)
        moved += 1
    return moved


def _constants(graph) -> dict:
    from onnx import numpy_helper

    out = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for n in graph.node:
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            out[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)
    return out


def _uses(graph) -> dict:
    uses: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            uses.setdefault(i, []).append(n)
    return uses


def _toposort(graph) -> None:
    ready = {i.name for i in graph.input} | {i.name for i in graph.initializer} | {""}
    todo, order = list(graph.node), []
    while todo:
        rest = []
        for n in todo:
            (order.append(n), ready.update(n.output)) if all(i in ready for i in n.input) else rest.append(n)
        if len(rest) == len(todo):
            raise ValueError("graph has a cycle or a missing input")
        todo = rest
    del graph.node[:]
    graph.node.extend(order)


def _merge_slices(graph) -> int:
    """Fold chains of constant Slices on distinct axes (the tracer's x[:, a:b, c:d, e:f], one copy
    per axis) into one Slice. Returns the number of Slices removed."""
    from onnx import numpy_helper

    merged = 0
    while True:
        consts, uses = _constants(graph), _uses(graph)
        producer = {o: n for n in graph.node for o in n.output}
        pair = None
        for b in graph.node:
            a = producer.get(b.input[0]) if b.op_type == "Slice" else None
            if (a is not None and a.op_type == "Slice" and len(uses[a.output[0]]) == 1
                    and all(len(n.input) == 5 and all(i in consts for i in n.input[1:]) for n in (a, b))
                    and not set(consts[a.input[3]].tolist()) & set(consts[b.input[3]].tolist())):
                pair = a, b
                break
        if pair is None:
            return merged
        a, b = pair
        names = []
        for k, what in enumerate(("starts", "ends", "axes", "steps"), start=1):
            name = f"{b.output[0]}_merged_{what}"
            graph.initializer.append(numpy_helper.from_array(
                np.concatenate([consts[a.input[k]], consts[b.input[k]]]).astype(np.int64), name))
            names.append(name)
        b.input[:] = [a.input[0], *names]
        graph.node.remove(a)
        merged += 1


_DATA_MOVES = ("Reshape", "Transpose", "Slice")


def _late_dequantize(graph) -> int:
    """Move each per-tensor DequantizeLinear below the Reshape/Transpose/Slice chain that consumes it
    (the sub-pixel interleave), so that chain moves uint8 instead of float32. Exact: per-tensor
    dequantisation commutes with data movement. A DQ stops above an op whose output has several
    consumers (onnxruntime would copy a shared DQ once per consumer), and Shape ops read the uint8
    tensor (same shape). Returns the number of moves."""
    consts = _constants(graph)
    outputs = {o.name for o in graph.output}
    moved = 0
    while True:
        uses = _uses(graph)
        for dq in graph.node:
            if dq.op_type != "DequantizeLinear" or consts.get(dq.input[1], np.zeros(2)).size != 1:
                continue
            nxt = uses.get(dq.output[0], [])
            shapes = [n for n in nxt if n.op_type == "Shape"]            # the tracer's reshape targets
            nxt = [n for n in nxt if n.op_type != "Shape"]
            for n in shapes:
                n.input[0] = dq.input[0]
            if len(nxt) == 1 and nxt[0].op_type in _DATA_MOVES and nxt[0].input[0] == dq.output[0] \
                    and dq.output[0] not in outputs and nxt[0].output[0] not in outputs \
                    and len([n for n in uses.get(nxt[0].output[0], []) if n.op_type != "Shape"]) == 1:
                mv, y = nxt[0], nxt[0].output[0]
                mv.input[0], mv.output[0] = dq.input[0], y + "_u8"
                dq.input[0], dq.output[0] = y + "_u8", y
                moved += 1
                break
        else:
            _toposort(graph)
            return moved


def _exact_skip_inputs(graph) -> int:
    """Each Add that reads a tensor through a QuantizeLinear -> DequantizeLinear pair reads the fp32
    tensor itself, unless a Conv made it: the identity paths of the residual fusion
    (FusionResidualGraph) stay exact, the convolutions keep quantized inputs and outputs (QLinearConv).
    Returns the number of inputs rewired."""
    producer = {o: n for n in graph.node for o in n.output}
    changed = 0
    for add in (n for n in graph.node if n.op_type == "Add"):
        for j, name in enumerate(add.input):
            dq = producer.get(name)
            q = producer.get(dq.input[0]) if dq is not None and dq.op_type == "DequantizeLinear" else None
            if q is None or q.op_type != "QuantizeLinear":
                continue
            src = producer.get(q.input[0])  # None: a graph input
            if src is None or src.op_type != "Conv":
                add.input[j] = q.input[0]
                changed += 1
    return changed


def _norm_on_codes(graph) -> int:
    """Feed each ChannelLastGroupNorm that reads a dequantized tensor the uint8 codes instead (a Cast):
    GroupNorm is invariant to x = s (q - zp) but for its eps, which becomes eps / s^2 (the norm's
    `eps_sq` input, given an initializer of its own). Saves the DequantizeLinear, which onnxruntime
    runs once per consumer of the norm's input. Returns the number of norms changed."""
    from onnx import TensorProto, helper, numpy_helper

    consts, uses = _constants(graph), _uses(graph)
    eps_inits = {i.name for i in graph.initializer if i.name.endswith(".eps_sq")}
    for n in graph.node:                                    # the tracer shares equal initializers via Identity
        if n.op_type == "Identity" and n.input[0] in eps_inits:
            consts[n.output[0]] = consts[n.input[0]]
            eps_inits.add(n.output[0])
    changed = 0
    for k, dq in enumerate(list(graph.node)):
        if dq.op_type != "DequantizeLinear" or consts.get(dq.input[1], np.zeros(2)).size != 1:
            continue
        readers = [n for n in uses.get(dq.output[0], []) if n.op_type != "Shape"]
        if len(readers) != 1 or readers[0].op_type != "Reshape":
            continue
        scope = readers[0].name.rsplit("/", 1)[0] + "/"                     # "/gn.1/" of "/gn.1/Reshape"
        adds = [n for n in graph.node if n.name.startswith(scope) and set(n.input) & eps_inits]
        if len(adds) != 1:
            continue
        slot = next(j for j, i in enumerate(adds[0].input) if i in eps_inits)
        scale = np.float32(consts[dq.input[1]].reshape(()))
        name = scope.strip("/").replace("/", ".") + ".eps_codes"
        eps = consts[adds[0].input[slot]] / (scale * scale)
        graph.initializer.append(numpy_helper.from_array(eps.astype(np.float32), name))
        adds[0].input[slot] = name
        graph.node.remove(dq)
        graph.node.insert(k, helper.make_node("Cast", [dq.input[0]], [dq.output[0]], name=dq.name + "_codes",
                                              to=TensorProto.FLOAT))
        changed += 1
    return changed


def _write_manifest(out_dir: Path, precisions, tau_occ: float, extra: dict, splits: dict | None = None) -> dict:
    """manifest.json: config, graph files per precision, the INT8 graphs cut at code-fed norms
    (`split_graphs`: {"int8": {graph: {"parts", "norms"}}}), sha256 of every file, `extra`."""
    names = [n for p in precisions for n in _files(p).values()]
    names += [n for spec in (splits or {}).values() for n in spec["parts"] + [spec.get("last_valid")] if n]
    files = {n: {"sha256": rt.sha256_of(out_dir / n), "bytes": (out_dir / n).stat().st_size}
             for n in dict.fromkeys(names)}
    manifest = {"format_version": rt.FORMAT_VERSION, "opset": OPSET,
                "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "config": dict(CONFIG, tau_occ=tau_occ),
                "graphs": {p: _files(p) for p in precisions}, "files": files, **extra}
    if splits:
        manifest["split_graphs"] = {"int8": splits}
    (out_dir / rt.MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def calibration_frames(calib: Path | None, n_frames: int, seed: int = 0, align: str = "redwood"):
    """(description, list of FrameCrops) from depth frames: `calib` (Redwood layout), else the shared
    Redwood folder when present, else the project's simulator (nbx_edge.sim; noted in the manifest)."""
    folder = Path(calib) if calib is not None else (cb.REDWOOD_DIR if cb.REDWOOD_DIR.is_dir() else None)
    if folder is None:
        frames = [cb.crops_of_frame(p) for _, p in cb.sim_frames(n_frames, seed)]
        return (f"nbx_edge.sim apartment seed {seed}, {n_frames} simulated depth frames "
                f"(no depth folder given or found)", [f for f in frames if f])
    if not folder.is_dir():
        raise FileNotFoundError(f"calibration folder not found: {folder}")
    ids = cb.frame_ids_in(folder)
    if not ids:
        raise ValueError(f"{folder}: no frame-XXXXXX.depth.png files")
    pick = [ids[i] for i in np.linspace(0, len(ids) - 1, n_frames).round().astype(int)]
    A = cb.REDWOOD_ALIGN if align == "redwood" else np.eye(4)
    frames = [cb.crops_of_frame(p) for _, p in cb.redwood_frames(folder, pick, align=A, seed=seed)]
    return f"{folder} frames {pick} (align: {align})", [f for f in frames if f]


class _Reader:
    """onnxruntime CalibrationDataReader over a list of feed dicts, with a tqdm bar."""

    def __init__(self, feeds: list[dict], desc: str, progress: bool):
        from tqdm import tqdm
        self._it = iter(tqdm(feeds, desc=desc, unit="batch", disable=not progress, leave=False))

    def get_next(self):
        return next(self._it, None)


def _calibration_feeds(nets: rt.Nets, frames, mlp_points: int = 2048, seed: int = 0) -> dict[str, list[dict]]:
    """Per-crop feeds (one crop per batch: the histogram calibrators need equal shapes) for every graph,
    the later graphs fed with the fp32 outputs of the earlier ones."""
    rng = np.random.default_rng(seed)
    feeds = {g: [] for g in rt.GRAPHS}
    for fc in frames:
        for b in range(len(fc.crop_lo)):
            m = fc.crop_index == b
            pts, ci = fc.points[m], np.zeros(int(m.sum()), np.int64)
            lo, hi = fc.crop_lo[b:b + 1], fc.crop_hi[b:b + 1]
            pooled = nets.pooled(pts, ci, lo, hi)
            feeds["encoder"].append({"pooled": pooled})
            lat = nets.encode_pooled(pooled)
            feeds["fusion"].append({"latent_mean": lat})
            fused = nets.fuse(lat)
            feeds["decoder"].append({"latents": fused})
            q = rt.grid_queries(fc.voxel_lo[b:b + 1]).reshape(1, -1, 3)
            q = q[:, rng.choice(q.shape[1], mlp_points, replace=False)]
            feat = rt.sample_volume(nets.feature_volume(fused), (q - lo[:, None]) / (hi - lo)[:, None])
            feeds["decoder_pos"].append({"points": q[0]})
            feeds["decoder_mlp"].append({"position": nets.position_terms(q[0]),
                                         "features": np.concatenate([feat[0], np.ones((mlp_points, 1), np.float32)], 1)})
    return feeds


@contextlib.contextmanager
def _quiet_root_logger():
    """The quantizer logs a 'consider pre-processing' warning per graph on the root logger."""
    logger = logging.getLogger()
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _quantize(nets_torch: tuple, out_dir: Path, feeds: dict, progress: bool) -> dict:
    """`<graph>.int8.onnx` for the graphs with QUANT_OPS, quantized from their exact_norm=False fp32 form;
    returns {graph: split spec} for those cut at code-fed norms (`norm_split`; the parts are written too)."""
    import onnxruntime as ort

    from tools.export.norm_split import split_at_code_norms

    ort.set_default_logger_severity(3)     # quiet the calibration sessions' warnings
    graphs = [g for g in rt.GRAPHS if QUANT_OPS[g]]
    splits = {}
    with tempfile.TemporaryDirectory() as src:
        _export_fp32(*nets_torch, Path(src), exact_norm=False, only=graphs)
        for g in graphs:
            _quantize_one(Path(src) / f"{g}.onnx", out_dir / f"{g}.int8.onnx", g, feeds[g], progress)
            spec = split_at_code_norms(out_dir / f"{g}.int8.onnx", out_dir, f"{g}.int8")
            if spec is not None:
                splits[g] = spec
    return splits


def _quantize_one(src: Path, dst: Path, g: str, feeds: list, progress: bool) -> None:
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    with tempfile.TemporaryDirectory() as tmp, _quiet_root_logger():
        quantize_static(str(src), str(dst), _Reader(feeds, f"calibrating {g}", progress),
                        quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, per_channel=True, op_types_to_quantize=QUANT_OPS[g],
                        calibrate_method=CalibrationMethod.Percentile,
                        extra_options={"WeightSymmetric": True, "CalibPercentile": CALIB_PERCENTILE,
                                       "CalibTempDir": tmp})
    model = onnx.load(str(dst))
    skips = _exact_skip_inputs(model.graph) if g == "fusion" else 0
    if skips + pool_before_dequantize(model.graph) + _late_dequantize(model.graph) + _norm_on_codes(model.graph):
        onnx.checker.check_model(model)
        onnx.save(model, str(dst))


def int8_agreement(fp32: rt.Nets, int8: rt.Nets, frames, tau_occ: float) -> dict:
    """Occupancy decisions of the INT8 pipeline vs fp32 on the 25^3 grids of the frames' crops."""
    thr = float(np.log(tau_occ / (1 - tau_occ)))
    a, b = [], []
    for fc in frames:
        outs = []
        for nets in (fp32, int8):
            lat = nets.fuse(nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi))
            outs.append(nets.decode_grid(lat, fc.crop_lo, fc.crop_hi, fc.voxel_lo).ravel())
        a.append(outs[0]), b.append(outs[1])
    return agreement_stats(np.concatenate(a), np.concatenate(b), thr, len(frames),
                           sum(len(f.crop_lo) for f in frames))


def agreement_stats(ref: np.ndarray, test: np.ndarray, logit_thr: float, n_frames: int, n_crops: int) -> dict:
    err = np.abs(ref.astype(np.float64) - test)
    return {"agreement_at_tau_occ": float(np.mean((ref >= logit_thr) == (test >= logit_thr))),
            "agreement_at_p_0_5": float(np.mean((ref >= 0) == (test >= 0))),
            "occupied_fraction_fp32_at_tau_occ": float(np.mean(ref >= logit_thr)),
            "max_abs_logit_error": float(err.max()), "mean_abs_logit_error": float(err.mean()),
            "fp32_logit_range": [float(ref.min()), float(ref.max())],
            "n_queries": int(ref.size), "n_frames": n_frames, "n_crops": n_crops}


def _torch_vs_ort(encoder, decoder, fusion, nets: rt.Nets, fc) -> float:
    """Max |logit| difference, torch vs the fp32 ORT pipeline, on one frame's crops."""
    import torch

    with torch.no_grad():
        lat = fusion(encoder(torch.from_numpy(fc.points), torch.from_numpy(fc.crop_index),
                             torch.from_numpy(fc.crop_lo), torch.from_numpy(fc.crop_hi)))
        q = rt.grid_queries(fc.voxel_lo).reshape(len(fc.voxel_lo), -1, 3)
        ref = decoder(lat, torch.from_numpy(fc.crop_lo), torch.from_numpy(fc.crop_hi), torch.from_numpy(q)).numpy()
    got = nets.decode_grid(nets.fuse(nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)),
                           fc.crop_lo, fc.crop_hi, fc.voxel_lo)
    return float(np.abs(ref.reshape(got.shape) - got).max())


def _source(ckpt) -> dict:
    if isinstance(ckpt, (str, Path)):
        return {"path": str(ckpt), "sha256": rt.sha256_of(Path(ckpt))}
    return {"path": None, "note": "modules passed in memory"}


def export_models(backbone, fusion, out_dir, calib=None, tau_occ: float = 0.05, int8: bool = True,
                  calib_frames: int = 16, eval_frames: int = 6, calib_align: str = "redwood",
                  threads: int = 2, progress: bool = True, frames=None) -> dict:
    """Export a model folder; returns the manifest.

    backbone: checkpoint path or (Encoder, Decoder); fusion: checkpoint path or FusionNet.
    frames: optional (description, [FrameCrops]) to calibrate and evaluate on instead of `calib`;
    the first `calib_frames` calibrate, the next `eval_frames` measure INT8 agreement.
    """
    from tools.export import nets_torch as nt

    encoder, decoder = nt.load_backbone(backbone) if isinstance(backbone, (str, Path)) else backbone
    fusion_net = nt.load_fusion(fusion) if isinstance(fusion, (str, Path)) else fusion
    if not 0 < tau_occ < 1:
        raise ValueError(f"tau_occ must be a probability in (0, 1), got {tau_occ}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = {"source": {"backbone": _source(backbone), "fusion": _source(fusion)}}

    _export_fp32(encoder, decoder, fusion_net, out_dir)
    _write_manifest(out_dir, ["fp32"], tau_occ, extra)
    fp32 = rt.Nets.load(out_dir, "fp32", threads=threads)
    if frames is None:
        desc, all_frames = calibration_frames(calib, calib_frames + eval_frames, align=calib_align)
    else:
        desc, all_frames = frames
    if len(all_frames) < 2:
        raise ValueError(f"calibration needs at least 2 frames with crops, got {len(all_frames)} ({desc})")
    n_cal = min(calib_frames, len(all_frames) - 1)
    cal, held_out = all_frames[:n_cal], all_frames[n_cal:]
    extra["fp32_vs_torch_max_abs_logit"] = _torch_vs_ort(encoder, decoder, fusion_net, fp32, held_out[0])
    if not int8:
        return _write_manifest(out_dir, ["fp32"], tau_occ, extra)

    splits = _quantize((encoder, decoder, fusion_net), out_dir, _calibration_feeds(fp32, cal), progress)
    _write_manifest(out_dir, ["fp32", "int8"], tau_occ, extra, splits)
    q8 = rt.Nets.load(out_dir, "int8", threads=threads)
    extra["int8"] = {"quantization": {"format": "QDQ", "activations": "uint8 asymmetric", "weights":
                                      "int8 symmetric per channel", "ops": QUANT_OPS,
                                      "calibration": f"Percentile {CALIB_PERCENTILE}, one crop per batch",
                                      "rewrites": "MaxPool on the uint8 tensor before DequantizeLinear + Relu "
                                                  "(pool_before_dequantize: same values); fusion quantized as "
                                                  "identity + residual convs, identity path fp32 "
                                                  "(FusionResidualGraph)"},
                     "calibration": {"source": desc, "n_frames": len(cal), "n_crops": sum(len(f.crop_lo) for f in cal)},
                     "agreement": int8_agreement(fp32, q8, held_out, tau_occ)}
    return _write_manifest(out_dir, ["fp32", "int8"], tau_occ, extra, splits)


def _cli():
    import typer

    app = typer.Typer(add_completion=False)

    @app.command()
    def run(backbone: Path = typer.Option(..., help="official-layout backbone checkpoint (.pt)"),
            fusion: Path = typer.Option(..., help="official-layout fusion checkpoint (.pt)"),
            out: Path = typer.Option(..., help="output model folder"),
            calib: Path = typer.Option(None, help="Redwood-layout depth frames to calibrate on "
                                                  "(default: ../shared Redwood frames if present)"),
            calib_align: str = typer.Option("redwood", help="'redwood' (y-up alignment of the Redwood "
                                                            "poses) or 'none' (poses already y-up)"),
            tau_occ: float = typer.Option(0.05, help="occupancy threshold (probability)"),
            calib_frames: int = typer.Option(16, help="frames to calibrate on"),
            eval_frames: int = typer.Option(6, help="held-out frames to measure INT8 agreement on"),
            fp32_only: bool = typer.Option(False, help="skip the INT8 export")):
        """Export fp32 and INT8 ONNX models with their manifest."""
        if calib_align not in ("redwood", "none"):
            raise typer.BadParameter("--calib-align must be 'redwood' or 'none'")
        try:
            m = export_models(backbone, fusion, out, calib=calib, tau_occ=tau_occ, int8=not fp32_only,
                              calib_frames=calib_frames, eval_frames=eval_frames, calib_align=calib_align)
        except (FileNotFoundError, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        print(json.dumps({k: m[k] for k in m if k in ("int8", "fp32_vs_torch_max_abs_logit", "graphs")}, indent=2))

    app()


if __name__ == "__main__":
    _cli()
