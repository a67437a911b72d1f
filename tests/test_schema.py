import struct

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from fdi_service.schema import (
    DecodeError,
    EstimateArrays,
    FaultCommand,
    decode_estimates,
    encode_estimates,
)


def _batch(rng, n=4):
    a = rng.normal(size=(n, 3, 3))
    return EstimateArrays(
        fleet="north-sea_1",
        filter_id=3,
        step=42,
        time=42.0,
        ship_ids=np.arange(n, dtype=np.int64) * 7,
        track_age=np.arange(n, dtype=np.int64),
        y_pred=rng.normal(size=(n, 3)),
        innovation=rng.normal(size=(n, 3)),
        innovation_cov=a @ np.swapaxes(a, 1, 2) + np.eye(3),
        u=rng.normal(size=(n, 3)),
        z=rng.normal(size=(n, 3)),
    )


def test_binary_roundtrip(rng):
    b = _batch(rng)
    out = decode_estimates(encode_estimates(b))
    for name in ("ship_ids", "track_age", "y_pred", "innovation", "u", "z"):
        assert_array_equal(getattr(out, name), getattr(b, name))
    np.testing.assert_allclose(out.innovation_cov, b.innovation_cov, rtol=0, atol=1e-15)
    assert (out.fleet, out.filter_id, out.step, out.time) == ("north-sea_1", 3, 42, 42.0)
    assert len(encode_estimates(b)) == 34 + len("north-sea_1") + 4 * (16 + 144)


def test_json_model_roundtrip(rng):
    b = _batch(rng, 2)
    m = b.to_model()
    back = EstimateArrays.from_model(type(m).model_validate_json(m.model_dump_json()))
    assert_array_equal(back.y_pred, b.y_pred)


def test_empty_batch(rng):
    b = _batch(rng, 0)
    assert decode_estimates(encode_estimates(b)).ship_ids.size == 0


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda p: p[:10], "truncated"),
        (lambda p: b"XXXX" + p[4:], "bad_magic"),
        (lambda p: p[:4] + struct.pack("<H", 99) + p[6:], "bad_version"),
        (lambda p: p + b"\0", "bad_length"),
    ],
)
def test_malformed_payloads(rng, mutate, reason):
    with pytest.raises(DecodeError) as e:
        decode_estimates(mutate(encode_estimates(_batch(rng))))
    assert e.value.reason == reason


def test_nan_and_bad_covariance(rng):
    b = _batch(rng)
    b.y_pred[1, 0] = np.nan
    with pytest.raises(DecodeError) as e:
        decode_estimates(encode_estimates(b))
    assert e.value.reason == "non_finite"
    b = _batch(rng)
    b.innovation_cov[0] = -np.eye(3)
    with pytest.raises(DecodeError) as e:
        decode_estimates(encode_estimates(b))
    assert e.value.reason == "bad_covariance"
    b = _batch(rng)
    b.ship_ids[1] = b.ship_ids[0]
    with pytest.raises(DecodeError) as e:
        decode_estimates(encode_estimates(b))
    assert e.value.reason == "bad_ids"


def test_fault_command_validation():
    with pytest.raises(ValueError, match="param"):
        FaultCommand(filter_id=1, param="x11", change=0.01)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="schema_version"):
        FaultCommand(schema_version=2, filter_id=1, param="d11", change=0.01)
