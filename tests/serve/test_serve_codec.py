"""The msgpack-numpy codec: wire-compatible with openpi_client.msgpack_numpy, and safe on hostile input."""

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy as openpi_codec

from duetwm.serve import codec


def _sample():
    return {
        "observation/joint_position": np.arange(7, dtype=np.float64) / 10,
        "img": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "mask": np.array([True, False]),
        "scalar": np.float32(1.5),
        "count": np.int64(-3),
        "nested": {"list": [1, 2.5, "x"], "t": np.zeros((0, 4), np.float32)},
        "text": "hello",
    }


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
            np.testing.assert_array_equal(a[k], b[k])
        elif isinstance(a[k], np.generic):
            assert type(a[k]) is type(b[k]) and a[k] == b[k]
        elif isinstance(a[k], dict):
            _assert_same(a[k], b[k])
        else:
            assert a[k] == b[k]


def test_roundtrip_both_ways_with_openpi_client():
    msg = _sample()
    _assert_same(msg, codec.unpackb(openpi_codec.packb(msg)))  # openpi -> ours
    _assert_same(msg, openpi_codec.unpackb(codec.packb(msg)))  # ours -> openpi
    _assert_same(msg, codec.unpackb(codec.packb(msg)))
    # Non-contiguous arrays travel in C order.
    x = np.arange(12.0).reshape(3, 4).T
    np.testing.assert_array_equal(openpi_codec.unpackb(codec.packb({"x": x}))["x"], x)


def test_wire_fields_are_openpi_bytes_keys():
    raw = msgpack.unpackb(codec.packb({"a": np.ones(2, np.float32)}), raw=False)
    assert set(raw["a"]) == {b"__ndarray__", b"data", b"dtype", b"shape"}
    assert raw["a"][b"dtype"] == "<f4" and raw["a"][b"shape"] == [2]


def _tagged(dtype, shape, data):
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}})


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c16", "<U3", "|S4", "<M8[s]", "not-a-dtype", "f4,f4"])
def test_forbidden_or_bad_dtypes_are_rejected(dtype):
    with pytest.raises(codec.CodecError, match="dtype"):
        codec.unpackb(_tagged(dtype, [1], b"\0" * 8))


def test_byte_count_and_shape_must_match():
    with pytest.raises(codec.CodecError, match="needs 24 bytes, got 16"):
        codec.unpackb(_tagged("<f8", [3], b"\0" * 16))
    with pytest.raises(codec.CodecError, match="shape"):
        codec.unpackb(_tagged("<f8", [-1], b""))
    with pytest.raises(codec.CodecError, match="shape"):
        codec.unpackb(_tagged("<f8", [1] * 9, b"\0" * 8))
    with pytest.raises(codec.CodecError, match="data"):
        codec.unpackb(_tagged("<f8", [1], "text"))


def test_object_arrays_cannot_be_sent():
    with pytest.raises(codec.CodecError, match="dtype object"):
        codec.packb({"x": np.array([object()], dtype=object)})
    with pytest.raises(codec.CodecError, match="type"):
        codec.packb({"x": {1, 2}})


def test_garbage_size_and_depth_limits():
    with pytest.raises(codec.CodecError, match="not a valid msgpack"):
        codec.unpackb(b"\xc1\xc1\xc1")  # 0xc1 is never used in msgpack
    with pytest.raises(codec.CodecError, match="more than one"):
        codec.unpackb(msgpack.packb(1) + msgpack.packb(2))
    with pytest.raises(codec.CodecError, match="exceeds the limit"):
        codec.unpackb(codec.packb({"x": np.zeros(2000, np.uint8)}), max_bytes=1024)
    deep = 1
    for _ in range(40):
        deep = [deep]
    with pytest.raises(codec.CodecError, match="deeper"):
        codec.unpackb(msgpack.packb(deep))
    with pytest.raises(codec.CodecError, match="binary"):
        codec.unpackb("a text frame")
    with pytest.raises(codec.CodecError, match="empty"):
        codec.unpackb(b"")


def test_decoded_arrays_are_read_only_views():
    out = codec.unpackb(codec.packb({"x": np.zeros(3)}))
    assert not out["x"].flags.writeable
