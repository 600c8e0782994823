"""Cut an INT8 graph at its code-fed GroupNorms, so that the runtime runs them in numba
(nbx_edge/code_norm.py) between the onnxruntime parts.

A code-fed norm (to_onnx._norm_on_codes) starts at a Cast `<...>_DequantizeLinear_codes` of uint8
codes and ends at the QuantizeLinear of the next convolution's input, after a Transpose from
channel-last to [B, C, D, H, W]. Part k ends at norm k's codes; part k+1 starts at its QuantizeLinear's
output, fed as channel-last uint8 `codes_cl` through that same Transpose (which cancels against
onnxruntime's NHWC layout for the INT8 convolution). The norm's parameters come from the graph.
"""

from __future__ import annotations

from pathlib import Path

from nbx_edge.code_norm import CODES_INPUT


def code_norms(model) -> list[dict]:
    """[{codes, quantized, perm, spec}] of the graph's code-fed norms in graph order: the codes tensor
    (norm input), the QuantizeLinear output it ends in, the Transpose's perm and the CodeNorm spec."""
    from onnx import helper, numpy_helper

    g = model.graph
    consts = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    readers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    found = []
    for cast in g.node:
        if cast.op_type != "Cast" or not cast.name.endswith("_DequantizeLinear_codes"):
            continue
        reshape = next(n for n in readers[cast.output[0]] if n.op_type == "Reshape")
        scope = reshape.name.rsplit("/", 1)[0]                              # "/gn.1"
        prefix = scope.strip("/").replace("/", ".")                          # "gn.1"
        quant = _first_downstream(cast.output[0], readers, "QuantizeLinear")
        transpose = producer.get(quant.input[0])
        if transpose is None or transpose.op_type != "Transpose":
            raise ValueError(f"{cast.name}: the norm's QuantizeLinear {quant.name} does not read a Transpose")
        weight = consts[prefix + ".weight"]
        spec = {"groups": int(weight.shape[0]), "weight": weight.reshape(-1).astype(float).tolist(),
                "bias": consts[prefix + ".bias"].reshape(-1).astype(float).tolist(),
                "eps_codes": float(consts[prefix + ".eps_codes"]),
                "scale_out": float(consts[quant.input[1]]), "zero_point_out": int(consts[quant.input[2]])}
        perm = list(helper.get_attribute_value(next(a for a in transpose.attribute if a.name == "perm")))
        found.append({"codes": cast.input[0], "quantized": quant.output[0], "perm": perm, "spec": spec})
    return found


def _first_downstream(tensor: str, readers: dict, op_type: str):
    """The first node of op_type reached breadth-first from tensor's readers."""
    seen, queue = set(), [tensor]
    while queue:
        nxt = []
        for t in queue:
            for n in readers.get(t, []):
                if n.op_type == op_type:
                    return n
                if n.name not in seen:
                    seen.add(n.name)
                    nxt.extend(n.output)
        queue = nxt
    raise ValueError(f"no {op_type} downstream of {tensor}")


def split_at_code_norms(src: Path, out_dir: Path, stem: str) -> dict | None:
    """Write `<stem>.part<k>.onnx` (k = 0..K) cut at src's K code-fed norms into out_dir; returns
    {"parts": [file names], "norms": [CodeNorm specs], "last_valid": file of `_valid_last_part`},
    or None when src has none."""
    import onnx
    from onnx import TensorProto, helper, utils

    model = onnx.load(str(src))
    norms = code_norms(model)
    if not norms:
        return None
    inputs = [i.name for i in model.graph.input]
    outputs = [o.name for o in model.graph.output]
    cuts = [[n["codes"]] for n in norms] + [outputs]
    parts = []
    for k, part_outputs in enumerate(cuts):
        name = f"{stem}.part{k}.onnx"
        path = Path(out_dir) / name
        part_inputs = inputs if k == 0 else [norms[k - 1]["quantized"]]
        utils.extract_model(str(src), str(path), part_inputs, part_outputs)
        if k:
            part = onnx.load(str(path))
            old = part.graph.input[0]
            part.graph.input.remove(old)
            part.graph.input.insert(0, helper.make_tensor_value_info(CODES_INPUT, TensorProto.UINT8,
                                                                     ["b", "d", "h", "w", "c"]))
            part.graph.node.insert(0, helper.make_node("Transpose", [CODES_INPUT], [old.name],
                                                       perm=norms[k - 1]["perm"], name="codes_cl_to_ncdhw"))
            onnx.checker.check_model(part)
            onnx.save(part, str(path))
        parts.append(name)
    spec = {"parts": parts, "norms": [n["spec"] for n in norms]}
    valid = _valid_last_part(Path(out_dir) / parts[-1], Path(out_dir) / f"{stem}.part{len(norms)}.valid.onnx")
    if valid is not None:
        spec["last_valid"] = valid
    return spec


def _valid_last_part(src: Path, dst: Path) -> str | None:
    """The last part with its 3^3 convolution unpadded (pads 0), written to dst: fed the codes of a
    sub-box grown by 1 on every side, it gives the full part's output on that sub-box exactly (the
    runtime crops the decoder volume to the box its grid queries read). Returns dst's name, or None
    when the part has no such convolution as its first."""
    import onnx

    part = onnx.load(str(src))
    convs = [n for n in part.graph.node if n.op_type == "Conv"]
    if not convs:
        return None
    attrs = {a.name: a for a in convs[0].attribute}
    if list(attrs["kernel_shape"].ints) != [3, 3, 3] or list(attrs["pads"].ints) != [1] * 6:
        return None
    attrs["pads"].ints[:] = [0] * 6
    onnx.checker.check_model(part)
    onnx.save(part, str(dst))
    return dst.name

