import dataclasses
import struct

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from fdi_service.schema import (
    MAX_SLICES,
    PHYSICAL_PARAMETERS,
    DecodeError,
    EstimateArrays,
    FaultCommand,
    FilterDescriptor,
    Grid,
    decode_estimates,
    encode_estimates,
    merge_slices,
    ship_slice,
    split_slices,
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
    assert out.source == 0
    # version 4: header, 2 dimension bytes, the source id, the slice, fleet, ids and ages,
    # 1 flag byte and 18 floats
    assert len(encode_estimates(b)) == 34 + 2 + 8 + 4 + len("north-sea_1") + 4 * (16 + 1 + 144)
    assert (out.slice_index, out.slice_count) == (0, 1)
    assert decode_estimates(encode_estimates(b, 2**64 - 1)).source == 2**64 - 1
    assert decode_estimates(encode_estimates(dataclasses.replace(b, source=7))).source == 7


def test_version_3_payload_still_read(rng):
    """Version 3 is version 4 without the slice: it reads as the whole batch (0 of 1)."""
    b = _batch(rng)
    p = bytearray(encode_estimates(dataclasses.replace(b, slice_index=0, slice_count=1), 99))
    v3 = bytes(p[:4]) + struct.pack("<H", 3) + bytes(p[6:44]) + bytes(p[48:])
    out = decode_estimates(v3)
    assert (out.source, out.slice_index, out.slice_count) == (99, 0, 1)
    for name in ("ship_ids", "track_age", "y_pred", "innovation", "u", "z"):
        assert_array_equal(getattr(out, name), getattr(b, name))
    with pytest.raises(DecodeError) as e:  # a version-4 header on a version-3 body
        decode_estimates(bytes(p[:44]) + bytes(p[48:]))
    assert e.value.reason in ("bad_slice", "bad_length")


def test_version_2_payload_still_read(rng):
    """Version 2 is version 3 without the source id: it reads as source 0 ("not said")."""
    b = _batch(rng)
    p = bytearray(encode_estimates(b, 12345))
    v2 = bytes(p[:4]) + struct.pack("<H", 2) + bytes(p[6:36]) + bytes(p[48:])
    out = decode_estimates(v2)
    assert out.source == 0
    for name in ("ship_ids", "track_age", "y_pred", "innovation", "u", "z"):
        assert_array_equal(getattr(out, name), getattr(b, name))
    with pytest.raises(DecodeError) as e:  # a version-3 header on a version-2 body
        decode_estimates(bytes(p[:4]) + struct.pack("<H", 3) + bytes(p[6:36]) + bytes(p[48:]))
    assert e.value.reason == "bad_length"


def _encode_v1(b: EstimateArrays) -> bytes:
    """The version-1 layout (no dimension bytes, no flags, 3 outputs and 3 inputs), written
    from its documentation: what a publisher of version 1 sends."""
    fleet = b.fleet.encode()
    n = b.ship_ids.size
    tri = np.triu_indices(3)
    rows = np.concatenate(
        [b.y_pred, b.innovation, b.innovation_cov[:, tri[0], tri[1]], b.u, b.z], axis=1
    )
    head = struct.pack("<4sHHIqdIH", b"FDIE", 1, 0, b.filter_id, b.step, b.time, n, len(fleet))
    return (
        head
        + fleet
        + b.ship_ids.astype("<i8").tobytes()
        + b.track_age.astype("<i8").tobytes()
        + rows.astype("<f8").tobytes()
    )


def test_version_1_payload_still_read(rng):
    b = _batch(rng)
    out = decode_estimates(_encode_v1(b))
    for name in ("ship_ids", "track_age", "y_pred", "innovation", "u", "z"):
        assert_array_equal(getattr(out, name), getattr(b, name))
    assert out.measured is None and out.measured_mask.all()


def test_kinematic_batch_roundtrip(rng):
    """Two outputs, no input, a predict-only ship: the version-2 layout."""
    n = 3
    a = rng.normal(size=(n, 2, 2))
    b = EstimateArrays(
        fleet="solent",
        filter_id=1,
        step=7,
        time=70.0,
        ship_ids=np.array([3, 5, 9]),
        track_age=np.array([1, 2, 3]),
        y_pred=rng.normal(size=(n, 2)),
        innovation=np.array([[0.1, 0.2], [0.0, 0.0], [0.3, -0.1]]),
        innovation_cov=a @ np.swapaxes(a, 1, 2) + np.eye(2),
        u=np.zeros((n, 0)),
        z=rng.normal(size=(n, 2)),
        measured=np.array([True, False, True]),
    )
    p = encode_estimates(b)
    assert len(p) == 34 + 2 + 8 + 4 + len("solent") + n * (16 + 1 + 8 * (2 + 2 + 3 + 0 + 2))
    out = decode_estimates(p)
    assert out.u.shape == (3, 0) and out.innovation_cov.shape == (3, 2, 2)
    assert_array_equal(out.measured, b.measured)
    assert_array_equal(out.innovation_cov, b.innovation_cov)
    back = EstimateArrays.from_model(out.to_model())
    assert_array_equal(back.measured, b.measured)
    assert back.u.shape == (3, 0)
    bad = bytearray(p)
    bad[34] = 5  # five outputs
    with pytest.raises(DecodeError) as e:
        decode_estimates(bytes(bad))
    assert e.value.reason == "bad_dims"


def test_json_model_roundtrip(rng):
    b = _batch(rng, 2)
    m = b.to_model()
    back = EstimateArrays.from_model(type(m).model_validate_json(m.model_dump_json()))
    assert_array_equal(back.y_pred, b.y_pred)


def test_slices_split_and_merge(rng):
    """A batch cut in slices by ship_slice: each slice holds its ships, travels as version
    4, and the merged slices are the batch again; a slice that holds another slice's ship,
    or a count out of range, is a bad_slice."""
    b = dataclasses.replace(_batch(rng, 40), measured=rng.random(40) < 0.7)
    parts = split_slices(b, 3)
    assert [p.slice_index for p in parts] == [0, 1, 2]
    assert sum(p.ship_ids.size for p in parts) == 40
    for p in parts:
        assert (ship_slice(p.ship_ids, 3) == p.slice_index).all()
    wire = [decode_estimates(encode_estimates(p)) for p in parts]
    assert [(w.slice_index, w.slice_count) for w in wire] == [(0, 3), (1, 3), (2, 3)]
    back = merge_slices(wire[::-1])
    assert (back.slice_index, back.slice_count) == (0, 1)
    for name in ("ship_ids", "track_age", "y_pred", "innovation", "innovation_cov", "u", "z"):
        assert_array_equal(getattr(back, name), getattr(b, name))
    assert_array_equal(back.measured, b.measured)
    some = merge_slices([wire[0], wire[2]])
    assert set(some.ship_ids) == set(parts[0].ship_ids) | set(parts[2].ship_ids)
    with pytest.raises(ValueError, match="two slices"):
        merge_slices([wire[1], wire[1]])
    with pytest.raises(ValueError, match="different"):
        merge_slices([wire[0], dataclasses.replace(wire[1], step=43)])
    wrong = dataclasses.replace(parts[1], slice_index=0)  # slice 1's ships said to be slice 0
    with pytest.raises(DecodeError) as e:
        decode_estimates(encode_estimates(wrong))
    assert e.value.reason == "bad_slice"
    empty = _batch(rng, 0)
    for bad in ((3, 3), (0, 0), (0, MAX_SLICES + 1)):
        payload = encode_estimates(
            dataclasses.replace(empty, slice_index=bad[0], slice_count=bad[1])
        )
        with pytest.raises(DecodeError) as e:
            decode_estimates(payload)
        assert e.value.reason == "bad_slice", bad
    assert split_slices(b, 1) == [b]
    with pytest.raises(ValueError):
        split_slices(b, 0)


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
        FaultCommand(schema_version=5, filter_id=1, param="d11", change=0.01)
    assert FaultCommand(schema_version=1, filter_id=1, param="d11", change=0.01).filter_id == 1


def test_fault_commands_of_each_kind():
    old = FaultCommand.model_validate_json('{"filter_id": 2, "param": "d11", "change": 0.01}')
    assert (old.kind, old.target, old.what) == ("param", "filter 2", "d11 +1 %")
    q = FaultCommand(kind="q_scale", filter_id=2, change=10.0)
    assert (q.target, q.what) == ("filter 2", "q_scale x10")
    b = FaultCommand(kind="bias_x", sensor_id=3, change=5.0)
    assert (b.target, b.what) == ("sensor 3", "bias_x 5 m")
    assert FaultCommand(kind="latency", sensor_id=0, change=2.0).what == "latency 2 s"
    assert FaultCommand(kind="dropout", sensor_id=0, change=0.5).what == "dropout 0.5 of reports"
    bad = [
        (dict(kind="q_scale", sensor_id=1, change=2.0), "names filter_id, not sensor_id"),
        (dict(kind="bias_x", filter_id=1, change=2.0), "names sensor_id, not filter_id"),
        (dict(kind="q_scale", filter_id=1, param="d11", change=2.0), "only then"),
        (dict(kind="param", filter_id=1, change=0.01), "only then"),
        (dict(filter_id=1, param="d11", change=0.6), "relative change in"),
        (dict(kind="r_scale", filter_id=1, change=0.0), "factor in"),
        (dict(kind="latency", sensor_id=1, change=-1.0), "latency must be >= 0"),
        (dict(kind="dropout", sensor_id=1, change=1.5), "share of reports"),
        (dict(kind="bias_y", sensor_id=1, change=float("inf")), "finite"),
    ]
    for fields, message in bad:
        with pytest.raises(ValueError, match=message):
            FaultCommand(**fields)


# ---------------------------------------------------------------- descriptors, version 2
def _descriptor(**kw):
    base = dict(
        fleet="solent",
        filter_id=0,
        n_filters=4,
        grid=Grid(rows=2, cols=2, cell_size=6000.0, origin=(-6000.0, -6000.0)),
        cell_centre=(-3000.0, -3000.0),
        cell_spread=3000.0,
        coverage=(-6000.0, 0.0, -6000.0, 0.0),
        model_kind="cv",
        filter_kind="kf-cv",
        parameters={"accel_psd": 0.05},
        ts=10.0,
        process_noise=(0.05 * np.eye(4)).tolist(),
        measurement_noise=(100.0 * np.eye(2)).tolist(),
    )
    base.update(kw)
    return FilterDescriptor(**base)


def test_descriptor_kinds_and_their_dimensions():
    d = _descriptor()
    assert d.output_channels == ("x", "y") and d.input_channels == ()
    assert _descriptor(outputs=("x", "y", "course"), measurement_noise=np.eye(3).tolist())
    ct = _descriptor(
        model_kind="ct",
        parameters={"accel_psd": 0.05, "turn_psd": 1e-6},
        process_noise=np.eye(5).tolist(),
    )
    assert ct.output_channels == ("x", "y")
    f = np.eye(4)
    f[0, 2] = f[1, 3] = 10.0
    lin = _descriptor(
        model_kind="linear",
        parameters={},
        linear={"f": f.tolist(), "h": np.eye(2, 4).tolist()},
    )
    assert lin.linear is not None
    # version 1 (ship3dof with its nine parameters) stays readable
    ship = _descriptor(
        schema_version=1,
        model_kind="ship3dof",
        parameters=dict.fromkeys(PHYSICAL_PARAMETERS, 1.0),
        process_noise=np.eye(6).tolist(),
        measurement_noise=np.eye(3).tolist(),
    )
    assert ship.output_channels == ("x", "y", "psi") and len(ship.input_channels) == 3


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(process_noise=np.eye(6).tolist()), "process_noise must be 4x4"),
        (dict(measurement_noise=np.eye(3).tolist()), "measurement_noise must be 2x2"),
        (dict(process_noise=[[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "symmetric"),
        (dict(process_noise=(-np.eye(4)).tolist()), "positive semi-definite"),
        (dict(measurement_noise=[[float("nan"), 0], [0, 1]]), "NaN"),
        (dict(parameters={}), "lack \\['accel_psd'\\]"),
        (dict(parameters={"accel_psd": float("inf")}), "not finite"),
        (dict(outputs=("y", "x")), "must be x, y"),
        (dict(outputs=("x", "y", "speed")), "unknown outputs"),
        (dict(model_kind="linear", parameters={}), "needs `linear`"),
        (dict(linear={"f": np.eye(4).tolist(), "h": np.eye(2, 4).tolist()}), "is for model_kind"),
        (dict(ts=float("inf")), "ts"),
    ],
)
def test_descriptor_validation(change, message):
    with pytest.raises(ValueError, match=message):
        _descriptor(**change)


def test_linear_descriptor_dimensions():
    f = np.eye(3).tolist()
    with pytest.raises(ValueError, match="linear.h must be 2x3"):
        _descriptor(
            model_kind="linear",
            parameters={},
            linear={"f": f, "h": np.eye(2, 4).tolist()},
            process_noise=np.eye(3).tolist(),
        )
    with pytest.raises(ValueError, match="no linear.b"):
        _descriptor(
            model_kind="linear",
            parameters={},
            inputs=("ax",),
            linear={"f": f, "h": np.eye(2, 3).tolist()},
            process_noise=np.eye(3).tolist(),
        )
