"""The shelf's wire protocol, calibration and filter, in-process (the services are tested in test_shelf.py)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.shelf import protocol
from twin.shelf_model import (Calibration, Converter, NotStill, ShelfConfig, capture_zero,
                              robot_to_shelf_deg, shelf_deg_to_counts)
from services.shelf.kalman import FilterConfig, JointFilter


def test_crc_is_ccitt_false():
    assert protocol.crc16(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value


def test_frame_round_trip_and_layout():
    counts = list(range(0, 4096, 205))[:20]
    raw = protocol.samples(65535, 0xFFFFFFFF, counts)
    assert raw[:2] == protocol.SYNC and len(raw) == protocol.frame_len(20) == protocol.MAX_FRAME_LEN
    p = protocol.FrameParser()
    (f,) = p.feed(raw)
    assert (f.type, f.seq, f.time_us, list(f.values)) == (protocol.SAMPLES, 65535, 0xFFFFFFFF, counts)


def test_byte_at_a_time_and_split_sync():
    frames = b"".join(protocol.samples(i, i * 1000, [i] * 6) for i in range(50))
    p = protocol.FrameParser()
    got = []
    for b in frames:
        got += p.feed(bytes([b]))
    assert [f.seq for f in got] == list(range(50)) and p.bytes_skipped == 0


def test_every_single_byte_error_is_rejected_and_the_next_frame_kept():
    good = [protocol.samples(i, i * 5000, [100 + i] * 20) for i in range(3)]
    for pos in range(2, len(good[1])):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(good[1])
            bad[pos] ^= flip
            p = protocol.FrameParser()
            seqs = [f.seq for f in p.feed(good[0] + bytes(bad) + good[2])]
            assert seqs == [0, 2], (pos, flip)
            assert p.bad_crc + p.malformed == 1, (pos, flip)
            assert p.bytes_skipped == 0 or pos == 10, (pos, flip, p.bytes_skipped)


def test_resync_after_garbage_is_bounded_and_counted():
    rng = np.random.default_rng(1)
    frame = protocol.samples(7, 1, [2048] * 20)
    garbage = bytes(int(x) for x in rng.integers(0, 256, 500) if x != 0xAA)
    p = protocol.FrameParser()
    got = p.feed(garbage + frame)
    assert [f.seq for f in got] == [7]
    assert p.bytes_skipped == len(garbage)
    # truncated frame (board reset mid-frame) followed by an intact one: the intact one survives
    p = protocol.FrameParser()
    got = p.feed(frame[:30] + protocol.samples(8, 2, [1] * 20))
    assert [f.seq for f in got] == [8] and p.bad_crc == 1


def test_counts_above_12_bits_are_malformed():
    p = protocol.FrameParser()
    assert p.feed(protocol.encode(protocol.SAMPLES, 1, 1, [4096, 1])) == []
    assert p.malformed == 1


def test_get_version_and_version_round_trip():
    raw = protocol.command(protocol.GET_VERSION)
    assert raw[3] == 0x84 and len(raw) == protocol.frame_len(0)
    p = protocol.FrameParser()
    (f,) = p.feed(raw)
    assert (f.type, f.seq, f.time_us, f.values) == (protocol.GET_VERSION, 0, 0, ())
    for text in ("tsc-twin shelf emulator 1.1.0", "odd 1", "x" * protocol.VERSION_TEXT_MAX, "tsc café 2.0"):
        raw = protocol.version_info(0xAA55, 0x89ABCDEF, text, 3, 1000)
        assert raw[2] == protocol.VERSION and raw[3] == 0x03  # protocol v1's frame, a new type
        p = protocol.FrameParser()
        (f,) = p.feed(b"\x00\x13" + raw + protocol.samples(5, 6, [7] * 3))[:1]
        assert (f.type, f.seq, f.time_us) == (protocol.VERSION_INFO, 0xAA55, 0x89ABCDEF)
        v = protocol.decode_version(f.values)
        assert (v.firmware, v.protocol, v.channels, v.max_rate_hz) == (text, 1, 3, 1000), v
        assert (p.good, p.bad_crc, p.malformed, p.bytes_skipped) == (2, 0, 0, 2)  # VERSION is not malformed
    v = protocol.decode_version(protocol.FrameParser().feed(protocol.version_info(0, 0, "tsc-twin shelf emulator 1.1.0",
                                                                                   20, 1000))[0].values)
    assert (v.name, v.version) == ("tsc-twin shelf emulator", "1.1.0")
    raw = protocol.version_info(0, 0, "a b 1", 20, 1000)   # 5 bytes: "a " "b " "1\0" on the wire, in order
    assert raw[protocol.HEADER_LEN + 6:-2] == b"a b 1\x00" and raw[10] == 6
    for bad in ("", "x" * (protocol.VERSION_TEXT_MAX + 1), "nul\0inside"):
        with pytest.raises(ValueError):
            protocol.version_info(0, 0, bad, 20, 1000)
    with pytest.raises(ValueError):
        protocol.version_info(0, 0, "ok 1", 21, 1000)


def test_a_corrupted_or_impossible_version_is_rejected():
    good = protocol.version_info(1, 2, "tsc-twin shelf firmware 1.1.0", 20, 1000)
    after = protocol.samples(9, 9, [1] * 20)
    for pos in range(2, len(good)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(good)
            bad[pos] ^= flip
            p = protocol.FrameParser()
            got = p.feed(bytes(bad) + after)
            assert [f.type for f in got] == [protocol.SAMPLES], (pos, flip, got)
            assert p.bad_crc + p.malformed == 1, (pos, flip)
    # intact CRC, impossible content: malformed (a firmware bug), never handed on
    for values in ((1, 20, 1000), (1, 0, 1000, 0x6261), (1, 21, 1000, 0x6261), (1, 20, 0, 0x6261),
                   (1, 20, 1000, 0x0000), (1, 20, 1000, 0x6200, 0x6363), (1, 20, 1000, 0xFFFE)):
        p = protocol.FrameParser()
        assert p.feed(protocol.encode(protocol.VERSION_INFO, 0, 0, values)) == [], values
        assert p.malformed == 1, values
        with pytest.raises(ValueError):
            protocol.decode_version(values)


def test_shelf_config_maps_to_table3_conventions():
    shelf = ShelfConfig.load("default")
    assert shelf.n_channels == 20
    assert shelf.joint_names == ["l_shoulder_pitch", "l_shoulder_roll", "l_elbow_pitch",
                                 "r_shoulder_pitch", "r_shoulder_roll", "r_elbow_pitch"]
    by_joint = {c.joint: c for c in shelf.mapped}
    # Joint 2 positive away from the trunk on BOTH arms, so abduction keeps its sign on both sides
    assert by_joint["l_shoulder_roll"].sign == by_joint["r_shoulder_roll"].sign == 1
    # pitch positive downwards; the shelf's zero (arms drooping) is the robot's +30 / +70 deg
    assert by_joint["l_shoulder_pitch"].sign == -1 and by_joint["l_shoulder_pitch"].offset_deg == 30.0


def test_converter_inverts_the_emulators_mapping():
    shelf = ShelfConfig.load("default")
    cal = Calibration.nominal(shelf)
    robot = np.array([[10.0, 5.0, 40.0, -15.0, -3.0, 55.0]])
    counts = shelf_deg_to_counts(cal, robot_to_shelf_deg(shelf, shelf.joint_names, robot))[0]
    rad, valid = Converter(shelf, cal).robot_rad(counts)
    assert valid.all()
    np.testing.assert_allclose(np.degrees(rad), robot[0], atol=1e-9)
    counts[shelf.mapped[2].channel] = 4095  # a worn track reads the rail
    _, valid = Converter(shelf, cal).robot_rad(counts)
    assert valid.tolist() == [True, True, False, True, True, True]


def test_capture_zero_finds_the_offset_and_refuses_motion():
    shelf = ShelfConfig.load("default")
    nominal = Calibration.nominal(shelf)
    rng = np.random.default_rng(0)
    true_zero = np.array(nominal.zero_count) + rng.uniform(-40, 40, 20)
    t = np.arange(400) / 200.0
    counts = true_zero + rng.normal(0, 7, (400, 20))
    cal = capture_zero(shelf, nominal, np.rint(counts), t)
    err_deg = (np.array(cal.zero_count) - true_zero) * 0.0732
    assert np.abs(err_deg).max() < 0.1
    moving = counts.copy()
    moving[:, 3] += np.linspace(0, 3.0 / 0.0732, 400)  # elbow flexes 3 deg
    with pytest.raises(NotStill, match="l_elbow_flexion"):
        capture_zero(shelf, nominal, np.rint(moving), t)


def test_kalman_reduces_noise_and_coasts_over_rejections():
    rng = np.random.default_rng(0)
    dt, n = 0.005, 2000
    t = np.arange(n) * dt
    truth = np.radians(np.stack([20 * np.sin(0.5 * t), 10 * np.cos(0.3 * t)], axis=1))
    z = truth + np.radians(0.6) * rng.standard_normal(truth.shape)
    valid = rng.random(truth.shape) > 0.05
    kf = JointFilter(2, FilterConfig(meas_std_deg=0.6))
    est = np.array([kf.step(dt, z[i], valid[i])[0] for i in range(n)])
    raw_rmse = np.sqrt(np.mean((z - truth)[200:] ** 2))
    kf_rmse = np.sqrt(np.mean((est - truth)[200:] ** 2))
    assert kf_rmse < 0.4 * raw_rmse and np.all(np.isfinite(est))


def test_calibration_json_round_trip(tmp_path):
    shelf = ShelfConfig.load("default")
    cal = Calibration.nominal(shelf)
    cal.zero_count[0] = 1234.5
    path = cal.save(tmp_path)
    assert json.loads(path.read_text())["zero_count"][0] == 1234.5
    assert Calibration.load_or_nominal(shelf, tmp_path).zero_count == cal.zero_count
    assert math.isclose(Calibration.load_or_nominal(shelf, tmp_path / "none").zero_count[0], 1000.0)
