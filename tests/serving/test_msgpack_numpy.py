"""Our msgpack_numpy must produce and read exactly what openpi-client 0.1.2's does."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy as openpi_msgpack

from collabvla.serving import msgpack_numpy

SAMPLES = {
    "observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
    "observation/state": np.linspace(-1, 1, 7).astype(np.float32),
    "f64": np.eye(3),
    "i16": np.array([[-3, 4]], dtype=np.int16),
    "bool": np.array([True, False]),
    "scalar": np.float32(2.5),
    "nested": {"list": [np.int64(3), "text", None], "empty": np.zeros((0, 4), np.float32)},
    "prompt": "pick the red cube",
}


def test_bytes_match_openpi() -> None:
    assert msgpack_numpy.packb(SAMPLES) == openpi_msgpack.packb(SAMPLES)
    assert msgpack_numpy.Packer().pack(SAMPLES) == openpi_msgpack.Packer().pack(SAMPLES)


@pytest.mark.parametrize("pack", [msgpack_numpy.packb, openpi_msgpack.packb], ids=["ours", "openpi"])
def test_round_trip(pack) -> None:
    back = msgpack_numpy.unpackb(pack(SAMPLES))
    for key in ("observation/image", "observation/state", "f64", "i16", "bool"):
        assert back[key].dtype == SAMPLES[key].dtype
        np.testing.assert_array_equal(back[key], SAMPLES[key])
    assert back["scalar"] == np.float32(2.5) and isinstance(back["scalar"], np.float32)
    assert back["nested"]["list"] == [3, "text", None]
    assert back["nested"]["empty"].shape == (0, 4)
    assert back["prompt"] == SAMPLES["prompt"]


def test_openpi_reads_ours() -> None:
    back = openpi_msgpack.unpackb(msgpack_numpy.packb(SAMPLES))
    np.testing.assert_array_equal(back["observation/image"], SAMPLES["observation/image"])


@pytest.mark.parametrize("value", [np.array([object()]), np.array([1 + 2j])])
def test_refuses_unsafe_dtypes_when_packing(value) -> None:
    with pytest.raises(ValueError, match="Unsupported dtype"):
        msgpack_numpy.packb({"x": value})


def test_refuses_object_arrays_when_unpacking() -> None:
    # openpi's own unpacker would build an object array from raw bytes (pointers); ours refuses it
    crafted = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]})
    with pytest.raises(ValueError, match="Unsupported dtype"):
        msgpack_numpy.unpackb(crafted)


def test_data_that_does_not_fit_the_shape_is_an_error() -> None:
    crafted = msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "|u1", b"shape": [2, 2]})
    with pytest.raises(TypeError):
        msgpack_numpy.unpackb(crafted)
