"""A minimal ONNX writer for tests: protobuf encoded by hand, so no `onnx` package is needed.

Only what tiny Conv/Add graphs use: float tensors, NCHW value infos, int-list attributes.
"""

from __future__ import annotations

import struct

import numpy as np


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field(num: int, value) -> bytes:
    if isinstance(value, int):
        return _varint(num << 3) + _varint(value)
    if isinstance(value, float):
        return _varint(num << 3 | 5) + struct.pack("<f", value)
    data = value.encode() if isinstance(value, str) else value
    return _varint(num << 3 | 2) + _varint(len(data)) + data


def tensor(name: str, array: np.ndarray) -> bytes:
    array = np.ascontiguousarray(array, np.float32)
    body = b"".join(_field(1, int(d)) for d in array.shape) + _field(2, 1) + _field(8, name)
    return body + _field(9, array.tobytes())


def value_info(name: str, shape: tuple[int, ...]) -> bytes:
    dims = b"".join(_field(1, _field(1, int(d))) for d in shape)
    tensor_type = _field(1, 1) + _field(2, dims)
    return _field(1, name) + _field(2, _field(1, tensor_type))


def node(op: str, inputs: list[str], outputs: list[str], **int_lists: list[int]) -> bytes:
    body = b"".join(_field(1, i) for i in inputs) + b"".join(_field(2, o) for o in outputs)
    body += _field(3, f"{op}_{outputs[0]}") + _field(4, op)
    for name, values in int_lists.items():
        body += _field(5, _field(1, name) + b"".join(_field(8, int(v)) for v in values) + _field(20, 7))
    return body


def model(nodes: list[bytes], initializers: list[bytes], inputs: list[bytes], outputs: list[bytes]) -> bytes:
    graph = (b"".join(_field(1, n) for n in nodes) + _field(2, "g")
             + b"".join(_field(5, t) for t in initializers)
             + b"".join(_field(11, i) for i in inputs) + b"".join(_field(12, o) for o in outputs))
    return _field(1, 7) + _field(2, "pf-tests") + _field(7, graph) + _field(8, _field(2, 13))


def conv1x1_model(weight: np.ndarray, bias: np.ndarray, size: tuple[int, int]) -> bytes:
    """One 1x1 convolution: (1, 3, h, w) input `x` -> (1, C, h, w) output `y`. weight (C, 3)."""
    w, h = size
    c = weight.shape[0]
    return model([node("Conv", ["x", "W", "B"], ["y"], kernel_shape=[1, 1])],
                 [tensor("W", weight.reshape(c, 3, 1, 1)), tensor("B", bias)],
                 [value_info("x", (1, 3, h, w))], [value_info("y", (1, c, h, w))])


def constant_stereo_model(disparity: float, size: tuple[int, int]) -> bytes:
    """Two inputs `left`, `right` -> (1, 1, h, w) constant disparity (weights zero, bias set)."""
    w, h = size
    zero = np.zeros((1, 3, 1, 1), np.float32)
    return model([node("Conv", ["left", "Wl", "Bl"], ["a"], kernel_shape=[1, 1]),
                  node("Conv", ["right", "Wr", "Br"], ["b"], kernel_shape=[1, 1]),
                  node("Add", ["a", "b"], ["disparity"])],
                 [tensor("Wl", zero), tensor("Bl", np.array([disparity], np.float32)),
                  tensor("Wr", zero), tensor("Br", np.zeros(1, np.float32))],
                 [value_info("left", (1, 3, h, w)), value_info("right", (1, 3, h, w))],
                 [value_info("disparity", (1, 1, h, w))])
