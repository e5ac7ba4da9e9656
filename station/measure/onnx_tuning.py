"""Exact graph tuning of the cascade's ONNX models: an in-memory rewrite with bit-identical outputs.

Why: onnxruntime runs PRelu as a generic broadcasting kernel that cannot join the blocked (NCHWc)
convolutions (up to a third of a net's time, data dependent). The cascade's sessions therefore run a
rewritten copy of each graph (made in memory; the .onnx files stay as shipped). The graph is edited at the
protobuf level so the runtime needs no onnx package.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Why: onnxruntime runs PRelu as a generic broadcasting kernel that cannot join the blocked (NCHWc)
# convolutions (up to a third of a net's time, data dependent). The sessions therefore run a rewritten
# copy of each graph (made in memory; the .onnx files stay as shipped) that computes bit-identical outputs:
# - PRelu before a MaxPool moves behind it when every slope is >= 0 (a non-decreasing function commutes
#   with max), so it runs on a quarter of the values;
# - PRelu(x, a) becomes Max(x, a x) when a <= 1, else Relu(x) + a Min(x, 0) (the same products);
# - heads the cascade does not read (P-Net / R-Net landmarks) are dropped;
# - P-Net's class and box heads become one Conv without the map-wide Softmax (``merge_heads``);
# - R-Net's 28 conv1 channels get 4 zero filters, so the blocked layout needs no conversions
#   (``pad_channels``; kept only where a check run gives the same bits).
# The graph is edited at the protobuf level so the runtime needs no onnx package.
_ONNX_FLOAT = 1  # TensorProto.FLOAT


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _fields(data: bytes) -> list[tuple[int, int, bytes, bytes]]:
    """A protobuf message's fields in order: (number, wire type, payload, the field's whole encoding)."""
    out = []
    pos = 0
    while pos < len(data):
        start = pos
        key, pos = _read_varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            end = _read_varint(data, pos)[1]
        elif wire == 1:
            end = pos + 8
        elif wire == 5:
            end = pos + 4
        elif wire == 2:
            length, pos = _read_varint(data, pos)
            end = pos + length
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if end > len(data):
            raise ValueError("truncated protobuf message")
        out.append((number, wire, data[pos:end], data[start:end]))
        pos = end
    return out


def _len_field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


@dataclass
class _GraphNode:
    """A NodeProto: the fields the rewrite reads, the others (attributes, domain ...) kept as encoded."""

    op_type: str
    inputs: list[str]
    outputs: list[str]
    name: str = ""
    other: bytes = b""  # the encoded fields other than input (1), output (2), name (3), op_type (4)

    @classmethod
    def parse(cls, data: bytes) -> _GraphNode:
        node = cls("", [], [])
        rest = []
        for number, wire, payload, whole in _fields(data):
            if wire == 2 and number == 1:
                node.inputs.append(payload.decode())
            elif wire == 2 and number == 2:
                node.outputs.append(payload.decode())
            elif wire == 2 and number == 3:
                node.name = payload.decode()
            elif wire == 2 and number == 4:
                node.op_type = payload.decode()
            else:
                rest.append(whole)
        node.other = b"".join(rest)
        return node

    def encode(self) -> bytes:
        parts = [_len_field(1, s.encode()) for s in self.inputs]
        parts += [_len_field(2, s.encode()) for s in self.outputs]
        parts += [_len_field(3, self.name.encode()), _len_field(4, self.op_type.encode()), self.other]
        return b"".join(parts)


def _tensor_name(data: bytes) -> str:
    return next((p.decode() for n, w, p, _ in _fields(data) if n == 8 and w == 2), "")


def _float_tensor(data: bytes) -> np.ndarray | None:
    """A float32 TensorProto's values with their shape (None: another type or layout)."""
    dims: list[int] = []
    dtype, raw, floats = 0, b"", []
    for number, wire, payload, _ in _fields(data):
        if number == 1 and wire == 0:
            dims.append(_read_varint(payload, 0)[0])
        elif number == 1 and wire == 2:
            pos = 0
            while pos < len(payload):
                value, pos = _read_varint(payload, pos)
                dims.append(value)
        elif number == 2 and wire == 0:
            dtype = _read_varint(payload, 0)[0]
        elif number == 9 and wire == 2:
            raw = payload
        elif number == 4 and wire in (2, 5):  # packed, or one fixed32 per value
            floats.append(payload)
    if dtype != _ONNX_FLOAT:
        return None
    values = np.frombuffer(raw if raw else b"".join(floats), dtype="<f4")
    if values.size != math.prod(dims):
        return None
    return values.reshape(dims).astype(np.float32)


def _float_initializer(name: str, values: np.ndarray) -> bytes:
    """A float32 TensorProto (dims, data_type, name, raw_data)."""
    body = b"".join(_varint(1 << 3) + _varint(d) for d in values.shape)
    body += _varint(2 << 3) + _varint(_ONNX_FLOAT)
    body += _len_field(8, name.encode()) + _len_field(9, values.astype("<f4").tobytes())
    return body


def _channel_slopes(slopes: np.ndarray | None) -> bool:
    """Slopes that vary over the channel axis only (C x 1 x 1, or one value): PRelu commutes with pooling."""
    return slopes is not None and (slopes.size == 1 or (slopes.ndim == 3 and slopes.shape[1:] == (1, 1)))


HEADS_OUTPUT = "heads"  # a tuned P-Net's one output: 2 class logits, then the 4 box offsets


def tune_graph(
    model: bytes, drop_outputs: Sequence[str] = (), merge_heads: bool = False, pad_channels: bool = False
) -> bytes:
    """An ONNX model (serialised) rewritten to run faster with the same results (see the section notes).

    ``drop_outputs``: graph outputs not wanted (absent ones are ignored); nodes feeding only them go too.
    ``merge_heads``: where ``prob`` is the Softmax of a 1 x 1 Conv beside the ``bbox`` Conv on the same
    features (P-Net), both become one Conv whose output ``heads`` holds the class logits then the box
    offsets: one head and no Softmax over the whole map (:class:`_Net` applies it to the cells it needs).
    ``pad_channels``: see :func:`_pad_conv_channels` (:class:`_Net` checks the result bit for bit).
    """
    top = _fields(model)
    graph_at = next((k for k, f in enumerate(top) if f[0] == 7 and f[1] == 2), None)
    if graph_at is None:
        raise ValueError("not an ONNX model: no graph")
    graph = _fields(top[graph_at][2])
    nodes = [_GraphNode.parse(f[2]) for f in graph if f[0] == 1 and f[1] == 2]
    inits = {_tensor_name(f[2]): f[2] for f in graph if f[0] == 5 and f[1] == 2}
    out_fields = [f for f in graph if f[0] == 12 and f[1] == 2]
    out_names = [_tensor_name_of_value(f[2]) for f in out_fields]
    keep = set(out_names) - set(drop_outputs)
    needed = set(keep)
    kept_nodes: list[_GraphNode] = []
    for node in reversed(nodes):  # ONNX nodes are in topological order
        if needed.intersection(node.outputs):
            kept_nodes.append(node)
            needed.update(node.inputs)
    nodes = kept_nodes[::-1]
    new_inits: dict[str, bytes] = {}
    new_outputs: list[bytes] = []
    merged = _merge_heads(nodes, inits) if merge_heads and {"prob", "bbox"} <= keep else None
    if merged is not None:
        nodes, new_inits = merged
        keep = (keep - {"prob", "bbox"}) | {HEADS_OUTPUT}
        new_outputs.append(_float_value_info(HEADS_OUTPUT, None))
    slopes = {
        n.inputs[1]: _float_tensor(inits[n.inputs[1]])
        for n in nodes
        if n.op_type == "PRelu" and len(n.inputs) == 2 and n.inputs[1] in inits
    }
    if pad_channels:
        nodes, padded = _pad_conv_channels(nodes, inits, slopes, keep)
        new_inits.update(padded)
    nodes = _pool_before_prelu(nodes, slopes, keep)
    rewritten: list[_GraphNode] = []
    for node in nodes:
        a = slopes.get(node.inputs[1]) if node.op_type == "PRelu" and len(node.inputs) == 2 else None
        if a is None or len(node.outputs) != 1:
            rewritten.append(node)
            continue
        (x, slope), (y,), tag = node.inputs, node.outputs, f"tuned/{node.outputs[0]}"
        if float(a.max()) <= 1.0:  # a x <= x for x >= 0 and a x >= x for x < 0 (negative a too)
            rewritten += [
                _GraphNode("Mul", [x, slope], [tag + "/ax"], tag + "/mul"),
                _GraphNode("Max", [x, tag + "/ax"], [y], tag + "/max"),
            ]
        else:  # x > 0: x + a 0; else 0 + a x
            zero = "tuned/zero"
            new_inits[zero] = _float_initializer(zero, np.zeros((), np.float32))
            rewritten += [
                _GraphNode("Relu", [x], [tag + "/pos"], tag + "/relu"),
                _GraphNode("Min", [x, zero], [tag + "/neg"], tag + "/min"),
                _GraphNode("Mul", [tag + "/neg", slope], [tag + "/aneg"], tag + "/mul"),
                _GraphNode("Add", [tag + "/pos", tag + "/aneg"], [y], tag + "/add"),
            ]
    used = {i for n in rewritten for i in n.inputs}
    produced = {o for n in rewritten for o in n.outputs}
    graph_inputs = {_tensor_name_of_value(f[2]) for f in graph if f[0] == 11 and f[1] == 2}
    body = [_len_field(1, n.encode()) for n in rewritten]
    for number, wire, payload, whole in graph:
        if wire == 2 and number == 1:
            continue
        if wire == 2 and number == 5 and _tensor_name(payload) not in used | graph_inputs:
            continue  # an initializer of a dropped head (onnxruntime would warn about it)
        if wire == 2 and number == 13 and _tensor_name_of_value(payload) not in produced:
            continue  # shape information of a tensor the rewrite renamed or dropped
        if wire == 2 and number == 12 and _tensor_name_of_value(payload) not in keep:
            continue
        body.append(whole)
    body += [_len_field(5, t) for t in new_inits.values()] + [_len_field(12, v) for v in new_outputs]
    new_graph = _len_field(7, b"".join(body))
    return b"".join(new_graph if k == graph_at else f[3] for k, f in enumerate(top))


NCHWC_BLOCK = 8  # onnxruntime's blocked layout on AVX2 (16 on AVX-512, a multiple of 8)


def _int_attribute(node: _GraphNode, name: str) -> int | None:
    """An INT attribute of a node (None: absent)."""
    for number, wire, payload, _ in _fields(node.other):
        if number == 5 and wire == 2:
            fields = _fields(payload)
            if any(n == 1 and p == name.encode() for n, _, p, _ in fields):
                return next((_read_varint(p, 0)[0] for n, w, p, _ in fields if n == 3 and w == 0), None)
    return None


def _pad_conv_channels(
    nodes: list[_GraphNode],
    inits: dict[str, bytes],
    slopes: dict[str, np.ndarray | None],
    graph_outputs: set[str],
) -> tuple[list[_GraphNode], dict[str, bytes]]:
    """Conv -> (MaxPool, PRelu)* -> Conv with C > 16 channels between them, C not a multiple of NCHWC_BLOCK:
    the first Conv gets zero filters up to the next multiple, the second zero weights for them.

    Why: onnxruntime keeps such a C in its blocked layout only for the second Conv (padding the channels
    with zeros itself), so it converts the first Conv's output back and forth around the pools (R-Net's 28
    channels: a tenth of its time). With the zero channels in the graph the layout stays blocked; the
    second Conv sees the same numbers in the same layout (its own padding were zeros too).
    """
    readers: dict[str, list[_GraphNode]] = {}
    for node in nodes:
        for name in node.inputs:
            readers.setdefault(name, []).append(node)
    new: dict[str, bytes] = {}
    renamed: dict[int, list[str]] = {}  # id(node) -> its new inputs
    for first in nodes:
        if first.op_type != "Conv" or len(first.inputs) != 3 or len(first.outputs) != 1:
            continue
        w_a, b_a = (_float_tensor(inits.get(n, b"")) for n in first.inputs[1:])
        if w_a is None or b_a is None or w_a.ndim != 4 or b_a.shape != (w_a.shape[0],):
            continue
        channels = w_a.shape[0]
        extra = -channels % NCHWC_BLOCK
        if channels <= 16 or extra == 0 or (_int_attribute(first, "group") or 1) != 1:
            continue
        chain, out = [], first.outputs[0]
        while len(readers.get(out, [])) == 1 and out not in graph_outputs:
            nxt = readers[out][0]
            if nxt.op_type not in ("MaxPool", "PRelu") or nxt.inputs[0] != out or len(nxt.outputs) != 1:
                break
            chain.append(nxt)
            out = nxt.outputs[0]
        users = readers.get(out, [])
        if not chain or len(users) != 1 or out in graph_outputs or users[0].op_type != "Conv":
            continue
        second = users[0]
        if id(first) in renamed or id(second) in renamed:
            continue  # already part of another padded pair
        w_b = _float_tensor(inits.get(second.inputs[1], b"")) if len(second.inputs) >= 2 else None
        if (
            w_b is None
            or w_b.ndim != 4
            or w_b.shape[1] != channels
            or (_int_attribute(second, "group") or 1) != 1
        ):
            continue
        prelus = [n for n in chain if n.op_type == "PRelu"]
        if any(len(n.inputs) != 2 or slopes.get(n.inputs[1]) is None for n in prelus):
            continue
        a_list = [slopes[n.inputs[1]] for n in prelus]
        if any(a is None or a.shape != (channels, 1, 1) for a in a_list):
            continue
        tag = f"tuned/pad/{first.outputs[0]}"
        arrays = {
            tag + "/w_a": np.concatenate([w_a, np.zeros((extra, *w_a.shape[1:]), np.float32)]),
            tag + "/b_a": np.concatenate([b_a, np.zeros(extra, np.float32)]),
            tag + "/w_b": np.concatenate(
                [w_b, np.zeros((w_b.shape[0], extra, *w_b.shape[2:]), np.float32)], 1
            ),
        }
        renamed[id(first)] = [first.inputs[0], tag + "/w_a", tag + "/b_a"]
        renamed[id(second)] = [second.inputs[0], tag + "/w_b", *second.inputs[2:]]
        for k, node in enumerate(prelus):
            a = slopes[node.inputs[1]]
            assert a is not None
            name = f"{tag}/slope{k}"
            arrays[name] = np.concatenate([a, np.zeros((extra, 1, 1), np.float32)])  # 0: PReLU(0) = 0
            slopes[name] = arrays[name]
            renamed[id(node)] = [node.inputs[0], name]
        new.update({name: _float_initializer(name, value) for name, value in arrays.items()})
    out_nodes = [
        _GraphNode(n.op_type, renamed[id(n)], n.outputs, n.name, n.other) if id(n) in renamed else n
        for n in nodes
    ]
    return out_nodes, new


def _merge_heads(
    nodes: list[_GraphNode], inits: dict[str, bytes]
) -> tuple[list[_GraphNode], dict[str, bytes]] | None:
    """prob = Softmax(Conv_c(x)) and bbox = Conv_b(x) -> heads = Conv(x, [W_c; W_b], [b_c; b_b]), or None."""
    producer = {o: n for n in nodes for o in n.outputs}
    soft, box = producer.get("prob"), producer.get("bbox")
    if soft is None or box is None or soft.op_type != "Softmax" or box.op_type != "Conv" or not soft.inputs:
        return None
    cls = producer.get(soft.inputs[0])
    if cls is None or cls.op_type != "Conv" or len(cls.inputs) != 3 or len(box.inputs) != 3:
        return None
    if cls.inputs[0] != box.inputs[0] or cls.other != box.other:
        return None
    if any(cls.outputs[0] in n.inputs for n in nodes if n is not soft):
        return None
    arrays = [_float_tensor(inits.get(name, b"")) for name in (*cls.inputs[1:], *box.inputs[1:])]
    w_c, b_c, w_b, b_b = arrays
    if w_c is None or b_c is None or w_b is None or b_b is None or w_c.shape[0] != 2:
        return None
    if w_c.ndim != 4 or w_c.shape[1:] != w_b.shape[1:] or b_c.ndim != 1 or b_b.ndim != 1:
        return None
    weight, bias = "tuned/heads/weight", "tuned/heads/bias"
    head = _GraphNode("Conv", [cls.inputs[0], weight, bias], [HEADS_OUTPUT], "tuned/heads", cls.other)
    rest = [n for n in nodes if n is not soft and n is not box and n is not cls]
    tensors = {
        weight: _float_initializer(weight, np.concatenate([w_c, w_b])),
        bias: _float_initializer(bias, np.concatenate([b_c, b_b])),
    }
    return [*rest, head], tensors


def _float_value_info(name: str, dims: Sequence[int | str] | None) -> bytes:
    """A ValueInfoProto of a float tensor (``dims``: sizes or symbolic names; None: shape unknown)."""
    tensor = _varint(1 << 3) + _varint(_ONNX_FLOAT)
    if dims is not None:
        shape = b"".join(
            _len_field(1, _len_field(2, d.encode()) if isinstance(d, str) else _varint(1 << 3) + _varint(d))
            for d in dims
        )
        tensor += _len_field(2, shape)
    return _len_field(1, name.encode()) + _len_field(2, _len_field(1, tensor))


def softmax_model(opset: int = 17) -> bytes:
    """An ONNX model: Softmax over the last axis of an n x 2 float tensor (``logits`` -> ``prob``).

    onnxruntime's Softmax computes each row alone, so on P-Net's class logits of some cells it gives what
    P-Net's own Softmax over the whole map gives there, bit for bit.
    """
    axis = _len_field(1, b"axis") + _varint(3 << 3) + _varint(1) + _varint(20 << 3) + _varint(2)  # INT
    node = _GraphNode("Softmax", ["logits"], ["prob"], "softmax", _len_field(5, axis)).encode()
    graph = _len_field(1, node) + _len_field(2, b"softmax")
    graph += _len_field(11, _float_value_info("logits", ["n", 2]))
    graph += _len_field(12, _float_value_info("prob", ["n", 2]))
    opset_id = _len_field(1, b"") + _varint(2 << 3) + _varint(opset)
    return _varint(1 << 3) + _varint(8) + _len_field(7, graph) + _len_field(8, opset_id)


def _tensor_name_of_value(data: bytes) -> str:
    """A ValueInfoProto's name (field 1)."""
    return next((p.decode() for n, w, p, _ in _fields(data) if n == 1 and w == 2), "")


def _pool_before_prelu(
    nodes: list[_GraphNode], slopes: dict[str, np.ndarray | None], graph_outputs: set[str]
) -> list[_GraphNode]:
    """PRelu -> MaxPool becomes MaxPool -> PRelu where PRelu is non-decreasing (slopes >= 0, per channel)
    and its output feeds only that pool."""
    readers: dict[str, list[int]] = {}
    for k, node in enumerate(nodes):
        for name in node.inputs:
            readers.setdefault(name, []).append(k)
    out: list[_GraphNode] = []
    moved: set[int] = set()
    for k, node in enumerate(nodes):
        if k in moved:
            continue
        a = slopes.get(node.inputs[1]) if node.op_type == "PRelu" and len(node.inputs) == 2 else None
        users = readers.get(node.outputs[0], []) if len(node.outputs) == 1 else []
        if (
            a is not None
            and _channel_slopes(a)
            and float(a.min()) >= 0.0
            and len(users) == 1
            and node.outputs[0] not in graph_outputs
        ):
            pool = nodes[users[0]]
            if pool.op_type == "MaxPool" and pool.inputs == node.outputs and len(pool.outputs) == 1:
                mid = f"tuned/{pool.outputs[0]}/pre"
                out += [
                    _GraphNode("MaxPool", [node.inputs[0]], [mid], pool.name, pool.other),
                    _GraphNode("PRelu", [mid, node.inputs[1]], pool.outputs, node.name, node.other),
                ]
                moved.add(users[0])
                continue
        out.append(node)
    return out
