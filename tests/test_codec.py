"""Codec: exact-byte golden tests for every frame kind, round trips, and decoder robustness."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings, strategies as st

from drivers.protocol import codec as c
from drivers.errors import ProtocolError
from drivers.protocol.constants import FrameKind, HeartbeatState, NmtCommand, classify

# ------------------------------------------------------------------ golden bytes


def test_nmt_golden():
    assert c.encode_nmt(NmtCommand.START, 5) == c.Frame(0x000, bytes.fromhex("0105"))
    assert c.encode_nmt(NmtCommand.RESET_COMMUNICATION, 0) == c.Frame(0x000, bytes.fromhex("8200"))
    assert c.decode_nmt(bytes.fromhex("8107")) == c.NmtMessage(NmtCommand.RESET_NODE, 7)
    with pytest.raises(ProtocolError, match="unknown command"):
        c.decode_nmt(bytes.fromhex("0305"))


def test_sync_golden():
    assert c.encode_sync(1) == c.Frame(0x080, b"\x01")
    assert c.encode_sync(240) == c.Frame(0x080, b"\xf0")
    assert c.encode_sync(None) == c.Frame(0x080, b"")
    assert c.decode_sync(b"") is None and c.decode_sync(b"\x07") == 7
    with pytest.raises(ProtocolError):
        c.encode_sync(241)
    with pytest.raises(ProtocolError):
        c.decode_sync(b"\x00")
    assert c.next_sync_counter(240) == 1 and c.next_sync_counter(5) == 6


def test_emcy_golden():
    f = c.encode_emcy(3, 0x8100, 0x11)
    assert f == c.Frame(0x083, bytes.fromhex("0081110000000000"))
    assert c.decode_emcy(f.data) == c.EmcyMessage(0x8100, 0x11, b"\0" * 5)
    assert c.encode_emcy(7, 0x8250, 0x10, b"\x01\x02").data == bytes.fromhex("5082100102000000")


def test_heartbeat_golden():
    assert c.encode_heartbeat(2, HeartbeatState.BOOTUP) == c.Frame(0x702, b"\x00")
    assert c.encode_heartbeat(16, HeartbeatState.OPERATIONAL) == c.Frame(0x710, b"\x05")
    assert c.decode_heartbeat(b"\x7f") is HeartbeatState.PRE_OPERATIONAL
    assert c.decode_heartbeat(b"\x84") is HeartbeatState.STOPPED  # toggle bit ignored


def test_sdo_expedited_golden():
    # read 0x6041:00 -> 2-byte answer 0x0237
    assert c.encode_sdo_request(c.SdoInitiateUpload(0x6041, 0)) == bytes.fromhex("4041600000000000")
    assert c.encode_sdo_response(c.SdoUploadResponse(0x6041, 0, data=b"\x37\x02")) == bytes.fromhex("4b41600037020000")
    assert c.decode_sdo_response(bytes.fromhex("4b41600037020000")) == c.SdoUploadResponse(0x6041, 0, data=b"\x37\x02")
    # write 0x1017:00 = 100 ms (UNSIGNED16) and its confirmation
    assert c.encode_sdo_request(c.SdoInitiateDownload(0x1017, 0, data=b"\x64\x00")) == bytes.fromhex("2b17100064000000")
    assert c.encode_sdo_response(c.SdoDownloadResponse(0x1017, 0)) == bytes.fromhex("6017100000000000")
    # 4-byte and 1-byte forms
    assert c.encode_sdo_request(c.SdoInitiateDownload(0x1016, 1, data=bytes.fromhex("c8000100"))) == bytes.fromhex("23161001c8000100")
    assert c.encode_sdo_response(c.SdoUploadResponse(0x1001, 0, data=b"\x10")) == bytes.fromhex("4f01100010000000")


def test_sdo_abort_golden():
    m = c.SdoAbortMessage(0x6071, 0, 0x06010002)
    assert c.encode_sdo_response(m) == bytes.fromhex("8071600002000106")
    assert c.decode_sdo_request(bytes.fromhex("8071600002000106")) == m


def test_sdo_segmented_upload_script():
    """Scripted exchange: read the 14-byte device name 0x1008 in two segments."""
    from drivers.protocol.od import ObjectStore, joint_dictionary
    from drivers.protocol.sdo import SdoServer, UploadTransfer

    srv = SdoServer(ObjectStore(joint_dictionary(), 1))
    assert srv.handle(bytes.fromhex("4008100000000000")) == bytes.fromhex("410810000e000000")
    assert srv.handle(bytes.fromhex("6000000000000000")) == bytes.fromhex("00") + b"LWA3-si"
    assert srv.handle(bytes.fromhex("7000000000000000")) == bytes.fromhex("11") + b"m joint"
    # the client side produces exactly these requests
    t = UploadTransfer(0x1008, 0)
    assert t.first() == bytes.fromhex("4008100000000000")
    assert t.step(bytes.fromhex("410810000e000000")) == bytes.fromhex("6000000000000000")
    assert t.step(bytes.fromhex("00") + b"LWA3-si") == bytes.fromhex("7000000000000000")
    assert t.step(bytes.fromhex("11") + b"m joint") is None
    assert t.result == b"LWA3-sim joint"


def test_sdo_segmented_download_script():
    """Scripted exchange: a 10-byte segmented download (first segment 7 bytes, last 3)."""
    from drivers.protocol.sdo import DownloadTransfer

    t = DownloadTransfer(0x2200, 0, b"ABCDEFGHIJ")
    assert t.first() == bytes.fromhex("21002200" "0a000000")
    assert t.step(bytes.fromhex("6000220000000000")) == bytes.fromhex("00") + b"ABCDEFG"
    # 3 bytes in the last segment: n = 4 unused bytes, c = 1, toggle 1 -> 0x10 | 4 << 1 | 1 = 0x19
    assert t.step(bytes.fromhex("2000000000000000")) == bytes.fromhex("19") + b"HIJ" + b"\0" * 4
    assert t.step(bytes.fromhex("3000000000000000")) is None and t.done


def test_joint_pdo_golden():
    d = c.encode_joint_tpdo1(0.5, -1.25, 3.21, 0.01)
    assert d == bytes.fromhex("20a10700" "1efb" "4101")  # 500000 urad, -1250 mrad/s, 321 counts
    fb = c.decode_joint_tpdo1(d, 0.01)
    assert fb.position == pytest.approx(0.5) and fb.velocity == pytest.approx(-1.25) and fb.torque == pytest.approx(3.21)
    assert c.encode_joint_tpdo2(0x0237, 0x00, 10) == bytes.fromhex("3702000a")
    assert c.decode_joint_tpdo2(bytes.fromhex("3702100a")) == c.JointStatus(0x0237, 0x10, 10)
    assert c.encode_joint_rpdo1(0x000F, -100.0, 0.05) == bytes.fromhex("0f00" "30f8")  # -2000 counts
    assert c.decode_joint_rpdo1(bytes.fromhex("0f0030f8"), 0.05).torque == pytest.approx(-100.0)


def test_ft_pdo_golden():
    d = c.encode_ft_tpdo1((1.0, -2.5, 100.0), 0)
    assert d == bytes.fromhex("6400" "06ff" "1027" "0000")
    assert c.decode_ft_tpdo1(d).force == pytest.approx((1.0, -2.5, 100.0))
    d2 = c.encode_ft_tpdo2((0.1, 0.0, -0.005), 513)
    assert d2 == bytes.fromhex("6400" "0000" "fbff" "0102")
    assert c.decode_ft_tpdo2(d2) == c.FtTorque(pytest.approx((0.1, 0.0, -0.005)), 513)


def test_encoders_refuse_values_that_do_not_fit():
    with pytest.raises(ProtocolError, match="target torque.*expected -32768..32767"):
        c.encode_joint_rpdo1(0x0F, 400.0, 0.01)
    with pytest.raises(ProtocolError, match="not finite"):
        c.encode_joint_tpdo1(math.nan, 0, 0, 0.01)
    with pytest.raises(ProtocolError, match="joint velocity"):
        c.encode_joint_tpdo1(0.0, 40.0, 0.0, 0.01)


def test_classify():
    assert classify(0x000) == (FrameKind.NMT, 0)
    assert classify(0x080) == (FrameKind.SYNC, 0)
    assert classify(0x081) == (FrameKind.EMCY, 1)
    assert classify(0x190) == (FrameKind.TPDO1, 16)
    assert classify(0x607) == (FrameKind.SDO_RX, 7)
    assert classify(0x70A) == (FrameKind.HEARTBEAT, 10)
    assert classify(0x100)[0] is FrameKind.UNKNOWN


# ------------------------------------------------------------------ properties

positions = st.floats(-2000.0, 2000.0)
velocities = st.floats(-32.0, 32.0)
torques = st.floats(-327.0, 327.0)


@given(positions, velocities, torques)
def test_joint_tpdo1_round_trip(q, dq, tau):
    fb = c.decode_joint_tpdo1(c.encode_joint_tpdo1(q, dq, tau, 0.01), 0.01)
    assert abs(fb.position - q) <= 0.5e-6 + 1e-12
    assert abs(fb.velocity - dq) <= 0.5e-3 + 1e-12
    assert abs(fb.torque - tau) <= 0.005 + 1e-12


@given(st.integers(0, 0xFFFF), st.floats(-1600.0, 1600.0))
def test_joint_rpdo1_round_trip(cw, tau):
    cmd = c.decode_joint_rpdo1(c.encode_joint_rpdo1(cw, tau, 0.05), 0.05)
    assert cmd.controlword == cw and abs(cmd.torque - tau) <= 0.025 + 1e-9


@given(st.lists(st.floats(-327.0, 327.0), min_size=3, max_size=3), st.integers(0, 0xFFFF))
def test_ft_round_trip(f, status):
    out = c.decode_ft_tpdo1(c.encode_ft_tpdo1(f, status))
    assert out.status == status and all(abs(a - b) <= 0.005 + 1e-9 for a, b in zip(out.force, f))


sdo_requests = st.one_of(
    st.builds(c.SdoInitiateDownload, st.integers(0, 0xFFFF), st.integers(0, 0xFF),
              data=st.binary(min_size=1, max_size=4)),
    st.builds(c.SdoInitiateDownload, st.integers(0, 0xFFFF), st.integers(0, 0xFF),
              size=st.one_of(st.none(), st.integers(0, 0xFFFFFFFF))),
    st.builds(c.SdoDownloadSegment, st.integers(0, 1), st.binary(max_size=7), st.booleans()),
    st.builds(c.SdoInitiateUpload, st.integers(0, 0xFFFF), st.integers(0, 0xFF)),
    st.builds(c.SdoUploadSegmentRequest, st.integers(0, 1)),
    st.builds(c.SdoAbortMessage, st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.integers(0, 0xFFFFFFFF)),
)
sdo_responses = st.one_of(
    st.builds(c.SdoUploadResponse, st.integers(0, 0xFFFF), st.integers(0, 0xFF),
              data=st.binary(min_size=1, max_size=4)),
    st.builds(c.SdoUploadResponse, st.integers(0, 0xFFFF), st.integers(0, 0xFF),
              size=st.one_of(st.none(), st.integers(0, 0xFFFFFFFF))),
    st.builds(c.SdoUploadSegment, st.integers(0, 1), st.binary(max_size=7), st.booleans()),
    st.builds(c.SdoDownloadResponse, st.integers(0, 0xFFFF), st.integers(0, 0xFF)),
    st.builds(c.SdoDownloadSegmentResponse, st.integers(0, 1)),
    st.builds(c.SdoAbortMessage, st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.integers(0, 0xFFFFFFFF)),
)


@given(sdo_requests)
def test_sdo_request_round_trip(m):
    data = c.encode_sdo_request(m)
    assert len(data) == 8
    assert c.decode_sdo_request(data) == m


@given(sdo_responses)
def test_sdo_response_round_trip(m):
    data = c.encode_sdo_response(m)
    assert len(data) == 8
    assert c.decode_sdo_response(data) == m


DECODERS = [
    c.decode_nmt, c.decode_sync, c.decode_emcy, c.decode_heartbeat,
    c.decode_sdo_request, c.decode_sdo_response, c.decode_joint_tpdo2, c.decode_ft_tpdo1,
    c.decode_ft_tpdo2, lambda d: c.decode_joint_tpdo1(d, 0.01), lambda d: c.decode_joint_rpdo1(d, 0.01),
]


@settings(max_examples=300)
@given(st.binary(min_size=0, max_size=8), st.sampled_from(range(len(DECODERS))))
def test_decoders_raise_only_protocol_error(data, which):
    try:
        DECODERS[which](data)
    except ProtocolError:
        pass


@given(st.sampled_from(list(c.DataType)), st.binary(max_size=8))
def test_unpack_value_raises_only_protocol_error(dt, data):
    try:
        v = c.unpack_value(dt, data)
    except ProtocolError:
        return
    if dt is not c.DataType.REAL32:
        assert c.pack_value(dt, v) == data


def test_pdo_layout_packs_like_the_values_one_by_one_and_refuses_what_pack_value_refuses():
    D = c.DataType
    layout = c.PdoLayout([D.INTEGER32, D.INTEGER16, D.UNSIGNED8, D.BOOLEAN])
    vals = [-500000, 1250, 255, 1]
    assert layout.pack(vals) == b"".join(c.pack_value(dt, v) for dt, v in zip(layout.dtypes, vals))
    assert layout.size == 8 and layout.unpack(layout.pack(vals)) == tuple(vals)
    for bad, msg in (([0x8000_0000, 0, 0, 0], "does not fit INTEGER32"), ([0, 0x8000, 0, 0], "does not fit INTEGER16"),
                     ([0, 0, 0, 2], "BOOLEAN must be 0 or 1"), ([0, 1.0, 0, 0], "INTEGER16 needs an int"),
                     ([True, 0, 0, 0], "needs an int")):
        with pytest.raises(c.ProtocolError, match=msg):
            layout.pack(bad)
    with pytest.raises(c.ProtocolError, match=r"PDO \(mapped length\)"):
        layout.unpack(b"\x00" * 7)
    with pytest.raises(c.ProtocolError, match="BOOLEAN must be 0 or 1"):
        layout.unpack(b"\x00" * 7 + b"\x02")
    with pytest.raises(c.ProtocolError, match="only integer types"):
        c.PdoLayout([D.VISIBLE_STRING])


# --------------------------------------------------------------------------- CAN FD profile

def test_fd_lengths_are_the_sixteen_dlc_lengths_and_pad_up():
    assert c.FD_DATA_LENGTHS == (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
    assert [c.fd_frame_length(n) for n in (0, 8, 9, 12, 13, 21, 25, 28, 33, 49, 64)] == \
        [0, 8, 12, 12, 16, 24, 32, 32, 48, 64, 64]
    for bad in (-1, 65):
        with pytest.raises(ProtocolError, match="0..64 data bytes"):
            c.fd_frame_length(bad)
    assert c.fd_padded(b"\x01" * 9) == b"\x01" * 9 + b"\x00" * 3
    assert c.fd_padded(b"\x01" * 8) == b"\x01" * 8


def test_fd_arm_rpdo_golden_bytes():
    """Per joint controlword UINT16 + torque INT16 at its scale, little-endian, in joint
    order; 3 joints fill a 12-byte FD frame exactly, 7 joints (28 bytes) pad to 32."""
    data = c.encode_fd_arm_rpdo([0x000F, 0x000F, 0x0002], [1.0, -0.5, 0.25], [0.01, 0.01, 0.05])
    assert data == bytes.fromhex("0f006400" "0f00ceff" "02000500")
    cmds = c.decode_fd_arm_rpdo(data, [0.01, 0.01, 0.05])
    assert [m.controlword for m in cmds] == [0x0F, 0x0F, 0x02]
    assert [m.torque for m in cmds] == pytest.approx([1.0, -0.5, 0.25])
    seven = c.encode_fd_arm_rpdo([0x0F] * 7, [0.01 * k for k in range(1, 8)], [0.01] * 7)
    assert seven == b"".join(bytes((0x0F, 0, k, 0)) for k in range(1, 8)) + b"\x00" * 4
    assert c.fd_arm_rpdo_length(7) == 32 and c.fd_arm_rpdo_length(16) == 64


def test_fd_arm_tpdo_golden_bytes():
    """The arm hub's TPDO: per joint the joint TPDO1's 8 bytes (position INT32 @ 1 urad,
    velocity INT16 @ 1 mrad/s, torque INT16 at its scale), little-endian, in joint order,
    then the joint sample status and the sample counter (a byte each); 3 joints (26 bytes)
    pad to a 32-byte FD frame, 7 joints (58 bytes) to 64."""
    scales = [0.01, 0.01, 0.05]
    data = c.encode_fd_arm_tpdo([0.5, -1.0, 1e-6], [-1.25, 0.001, 32.767], [3.21, -0.5, 1.0], scales)
    assert data == bytes.fromhex("20a10700" "1efb" "4101"  # 500000 urad, -1250 mrad/s, 321 counts
                                 "c0bdf0ff" "0100" "ceff"  # -1000000 urad, 1 mrad/s, -50 counts
                                 "01000000" "ff7f" "1400"  # 1 urad, 32767 mrad/s, 20 counts at 0.05
                                 "07" "00" + "00" * 6)  # every joint fresh, counter 0, padding
    assert c.fd_arm_tpdo_status(data, 3) == (0b111, 0)
    stale = c.encode_fd_arm_tpdo([0.5, -1.0, 1e-6], [-1.25, 0.001, 32.767], [3.21, -0.5, 1.0], scales, status=0b101,
                                 counter=200)
    assert stale[:24] == data[:24] and stale[24:] == bytes([0b101, 200]) + bytes(6)
    assert c.fd_arm_tpdo_status(stale, 3) == (0b101, 200)
    fb = c.decode_fd_arm_tpdo(data, scales)
    assert [f.position for f in fb] == pytest.approx([0.5, -1.0, 1e-6])
    assert [f.velocity for f in fb] == pytest.approx([-1.25, 0.001, 32.767])
    assert [f.torque for f in fb] == pytest.approx([3.21, -0.5, 1.0])
    for k in range(3):  # each slot is that joint's TPDO1, byte for byte
        assert data[8 * k:8 * k + 8] == c.encode_joint_tpdo1(fb[k].position, fb[k].velocity, fb[k].torque, scales[k])
    seven = c.encode_fd_arm_tpdo([0.001 * k for k in range(1, 8)], [0.0] * 7, [0.01 * k for k in range(1, 8)],
                                 [0.01] * 7)
    assert seven == b"".join((1000 * k).to_bytes(4, "little") + b"\x00\x00" + k.to_bytes(2, "little")
                             for k in range(1, 8)) + b"\x7f\x00" + b"\x00" * 6
    q, dq, tau = c.decode_fd_arm_tpdo_values(seven, [0.01] * 7)
    assert q == pytest.approx([0.001 * k for k in range(1, 8)]) and dq == [0.0] * 7
    assert tau == pytest.approx([0.01 * k for k in range(1, 8)])
    assert c.fd_arm_tpdo_length(7) == 64 and c.fd_arm_tpdo_length(3) == 32 and c.fd_arm_tpdo_length(2) == 20


def test_fd_arm_tpdo_refuses_what_does_not_fit():
    with pytest.raises(ProtocolError, match="joint 2 velocity: 40.0 is 40000 counts"):
        c.encode_fd_arm_tpdo([0.0, 0.0], [0.0, 40.0], [0.0, 0.0], [0.01, 0.01])
    with pytest.raises(ProtocolError, match="joint 1 position: value is not finite"):
        c.encode_fd_arm_tpdo([float("nan")], [0.0], [0.0], [0.01])
    with pytest.raises(ProtocolError, match="one velocity, torque and torque scale per position"):
        c.encode_fd_arm_tpdo([0.0, 0.0], [0.0], [0.0, 0.0], [0.01, 0.01])
    with pytest.raises(ProtocolError, match="1..7 joints"):
        c.encode_fd_arm_tpdo([0.0] * 8, [0.0] * 8, [0.0] * 8, [0.01] * 8)
    with pytest.raises(ProtocolError, match="status 0..0x3 and counter 0..255 expected, got 0x4 and 0"):
        c.encode_fd_arm_tpdo([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.01, 0.01], status=0b100)
    with pytest.raises(ProtocolError, match="CAN FD arm TPDO of 7 joints: expected 64 data bytes, got 56"):
        c.decode_fd_arm_tpdo_values(b"\x00" * 56, [0.01] * 7)


def test_fd_arm_rpdo_refuses_what_does_not_fit():
    with pytest.raises(ProtocolError, match="target torque 2: 400.0 is 40000 counts"):
        c.encode_fd_arm_rpdo([0x0F, 0x0F], [1.0, 400.0], [0.01, 0.01])
    with pytest.raises(ProtocolError, match="controlword 0x10000 of joint 1"):
        c.encode_fd_arm_rpdo([0x10000], [0.0], [0.01])
    with pytest.raises(ProtocolError, match="one controlword and one torque scale per torque"):
        c.encode_fd_arm_rpdo([0x0F], [0.0, 0.0], [0.01, 0.01])
    with pytest.raises(ProtocolError, match="1..16 joints"):
        c.encode_fd_arm_rpdo([0x0F] * 17, [0.0] * 17, [0.01] * 17)
    with pytest.raises(ProtocolError, match="CAN FD arm RPDO of 7 joints: expected 32 data bytes, got 28"):
        c.decode_fd_arm_rpdo(b"\x00" * 28, [0.01] * 7)


_any_float = st.floats(allow_nan=True, allow_infinity=True) | st.floats(-1e4, 1e4) | st.sampled_from(
    [2147.4836475, 2147.4836485, -2147.4836485, 32.7675, 32.7685, -32.7685, 0.0005, -0.0005, 0.0015])


@settings(max_examples=2000, deadline=None)
@given(q=_any_float, dq=_any_float, tau=_any_float, torque_scale=st.sampled_from([0.01, 0.05, 0.001]),
       rated=st.floats(0.5, 500.0))
def test_a_joints_sample_in_one_call_is_the_five_saturated_counts(q, dq, tau, torque_scale, rated):
    """The joint node's per-SYNC sample (one call) gives exactly what five saturated_counts
    give: rounding at the half-count boundaries, saturation to INT32/INT16 and 0 for a
    non-finite value included."""
    I16, I32 = c.DataType.INTEGER16, c.DataType.INTEGER32
    permille = rated / 1000
    assert c.joint_sample_counts(q, dq, tau, torque_scale, permille) == (
        c.saturated_counts(q, c.POSITION_SCALE, I32), c.saturated_counts(dq, c.VELOCITY_SCALE, I32),
        c.saturated_counts(dq, c.VELOCITY_SCALE, I16), c.saturated_counts(tau, torque_scale, I16),
        c.saturated_counts(tau, permille, I16))


def test_a_huge_finite_sample_saturates_instead_of_overflowing():
    """1e305 rad / 1e-6 rad per count overflows to inf before rounding: saturated, not raised."""
    I16, I32 = c.DataType.INTEGER16, c.DataType.INTEGER32
    assert c.saturated_counts(1e305, c.POSITION_SCALE, I32) == 0x7FFF_FFFF
    assert c.saturated_counts(-1e305, c.VELOCITY_SCALE, I16) == -0x8000
    assert c.joint_sample_counts(1e305, -1e305, 1e305, 0.01, 0.001) == (
        0x7FFF_FFFF, -0x8000_0000, -0x8000, 0x7FFF, 0x7FFF)


def test_sync_counter_decoding_keeps_its_checks_on_the_fast_path():
    assert [c.decode_sync(bytes([k])) for k in (1, 17, 240)] == [1, 17, 240]
    assert c.decode_sync(b"") is None
    for bad in (b"\x00", b"\xf1", b"\xff"):
        with pytest.raises(ProtocolError, match=f"SYNC counter {bad[0]} out of range 1..240"):
            c.decode_sync(bad)
    with pytest.raises(ProtocolError, match="SYNC"):
        c.decode_sync(b"\x01\x02")
