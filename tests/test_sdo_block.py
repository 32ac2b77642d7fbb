"""SDO block transfer (CiA 301), both sides: the frames against the CiA 301 byte layout, the
server frame by frame (blocks, a lost segment re-sent from the last acknowledged, CRC,
block size and sequence aborts, the protocol switch, the server's timeout), our client
against our server (also over a link that loses segments) and through ``ArmDriver``
between cycles, canopen's block transfer as the master against our node, and our client
against canopen's ``LocalNode`` (which has no block transfer: it switches an upload and
aborts a download)."""
from __future__ import annotations

import struct
import time

import can
import canopen
import pytest
from canopen.sdo.base import CrcXmodem
from hypothesis import given, settings, strategies as st

from drivers.bus import open_bus
from drivers.errors import NodeTimeout, SdoAbortError
from drivers.master.driver import ArmDriver
from drivers.master.sdo_client import SdoClient
from drivers.protocol.constants import Abort
from drivers.protocol.eds import EDS_DIR
from drivers.protocol.od import (
    FT_CALIBRATION_NOTE_DEFAULT, FT_CALIBRATION_NOTE_INDEX, JointParams, ObjectStore, ft_dictionary,
)
from drivers.protocol.sdo import (
    BlockDownloadTransfer, BlockUploadTransfer, SdoAbortMessage, SdoBlockAck, SdoBlockDownloadInitiate,
    SdoBlockDownloadResponse, SdoBlockEnd, SdoBlockEndResponse, SdoBlockSegment, SdoBlockUploadInitiate,
    SdoBlockUploadResponse, SdoBlockUploadStart, SdoServer, block_crc, decode_block_segment, decode_sdo_request,
    decode_sdo_response, encode_block_segment, encode_sdo_request, encode_sdo_response,
)
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.devices import JointIO, JointNode
from sim_target.runner import SimRunner

NOTE = FT_CALIBRATION_NOTE_INDEX
FT_NID = 16
MS = 1_000_000


def u32(v: int) -> bytes:
    return struct.pack("<I", v)


def abort_of(resp: bytes) -> tuple[int, int, int] | None:
    """(index, sub-index, code) of an SDO abort answer, else None."""
    return struct.unpack("<HBI", resp[1:8]) if resp[0] == 0x80 else None


def segment(seqno: int, data: bytes, last: bool = False) -> bytes:
    """A block segment by hand: byte 0 c | seqno, 7 data bytes."""
    return bytes([0x80 * last | seqno]) + data.ljust(7, b"\0")


def chunks(data: bytes) -> list[bytes]:
    return [data[i:i + 7] for i in range(0, len(data), 7)] or [b""]


@pytest.fixture
def store():
    return ObjectStore(ft_dictionary(), FT_NID)


@pytest.fixture
def server(store):
    return SdoServer(store)


# --------------------------------------------------------------------------- CRC and frames

def test_crc_is_crc16_ccitt_with_initial_value_0_as_canopen_computes_it():
    assert block_crc(b"123456789") == 0x31C3  # the check value of CRC-16/XMODEM
    assert block_crc(b"") == 0


@given(st.binary(max_size=300))
def test_crc_equals_canopens(data):
    crc = CrcXmodem()
    for i in range(0, len(data), 7):  # as canopen feeds it: segment by segment
        crc.process(data[i:i + 7])
    assert block_crc(data) == crc.final()


@pytest.mark.parametrize("msg, request_frame, hexa", [
    (SdoBlockDownloadInitiate(0x2104, 0, size=300), True, "c60421002c010000"),
    (SdoBlockDownloadInitiate(0x2104, 0, size=None, crc=False), True, "c004210000000000"),
    (SdoBlockDownloadResponse(0x2104, 0, 127), False, "a40421007f000000"),
    (SdoBlockUploadInitiate(0x1008, 0, 127, pst=20), True, "a40810007f140000"),
    (SdoBlockUploadResponse(0x1008, 0, size=14), False, "c60810000e000000"),
    (SdoBlockUploadStart(), True, "a300000000000000"),
    (SdoBlockAck(5, 127), True, "a2057f0000000000"),
    (SdoBlockAck(5, 127), False, "a2057f0000000000"),
    (SdoBlockEnd(3, 0xBEEF), True, "cdefbe0000000000"),  # 0xC1 | 3 << 2, CRC little-endian
    (SdoBlockEnd(0, 0x1234), False, "c134120000000000"),
    (SdoBlockEndResponse(), True, "a100000000000000"),
    (SdoBlockEndResponse(), False, "a100000000000000"),
])
def test_block_frames_have_the_cia301_byte_layout(msg, request_frame, hexa):
    encode, decode = (encode_sdo_request, decode_sdo_request) if request_frame else (
        encode_sdo_response, decode_sdo_response)
    assert encode(msg) == bytes.fromhex(hexa)
    assert decode(bytes.fromhex(hexa)) == msg


def test_block_segment_frame():
    frame = encode_block_segment(SdoBlockSegment(127, b"abc", last=True))
    assert frame == bytes.fromhex("ff") + b"abc\0\0\0\0"
    assert decode_block_segment(frame) == SdoBlockSegment(127, b"abc\0\0\0\0", True)


@pytest.mark.parametrize("msg", [
    SdoBlockUploadInitiate(0x1008, 0, 0), SdoBlockUploadInitiate(0x1008, 0, 128), SdoBlockAck(128, 1),
    SdoBlockAck(0, 0), SdoBlockEnd(8, 0), SdoBlockEnd(0, 0x10000), SdoBlockDownloadInitiate(0x1_0000, 0, 1),
])
def test_block_frames_out_of_range_are_refused_with_what_and_where(msg):
    with pytest.raises(ValueError, match="SDO"):
        encode_sdo_request(msg)


@pytest.mark.parametrize("seg", [SdoBlockSegment(0, b"", False), SdoBlockSegment(128, b"", False),
                                 SdoBlockSegment(1, b"12345678", False)])
def test_block_segments_out_of_range_are_refused(seg):
    with pytest.raises(ValueError, match="SDO block"):
        encode_block_segment(seg)


# --------------------------------------------------------------------------- server: download

def test_block_download_frame_by_frame(server, store):
    value = b"certificate 2026-12-22 #4711"  # 28 bytes: 4 segments, the last one full
    resp = server.serve(bytes.fromhex("c6042100") + u32(len(value)))
    assert resp == [bytes.fromhex("a40421007f000000")]  # crc supported, blksize 127
    segs = chunks(value)
    for k, data in enumerate(segs[:-1], 1):
        assert server.serve(segment(k, data)) == []  # inside the block: no answer
    assert server.serve(segment(len(segs), segs[-1], last=True)) == [bytes([0xA2, 4, 127]) + bytes(5)]
    end = struct.pack("<BH", 0xC1 | 0 << 2, block_crc(value)) + bytes(5)
    assert server.serve(end) == [bytes.fromhex("a100000000000000")]
    assert store.get(NOTE) == value.decode()


def test_block_download_over_several_blocks_with_a_lost_segment_resent_from_the_last_acknowledged(store):
    server = SdoServer(store, block_size=4)
    value = bytes(range(65, 65 + 40))  # 40 bytes: 6 segments, the last with 5
    assert server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, len(value))))[0][4] == 4
    segs = chunks(value)
    # block 1: segment 3 is lost; 4 arrives out of sequence and ends the block
    assert server.serve(segment(1, segs[0])) == server.serve(segment(2, segs[1])) == []
    assert server.serve(segment(4, segs[3])) == [encode_sdo_response(SdoBlockAck(2, 4))]
    # block 2 re-sends from segment 3 of the data, numbered from 1
    assert server.serve(segment(1, segs[2])) == server.serve(segment(2, segs[3])) == []
    assert server.serve(segment(3, segs[4])) == []
    assert server.serve(segment(4, segs[5], last=True)) == [encode_sdo_response(SdoBlockAck(4, 4))]
    end = encode_sdo_request(SdoBlockEnd(2, block_crc(value)))
    assert server.serve(end) == [encode_sdo_response(SdoBlockEndResponse())]
    assert store.get(NOTE) == value.decode()


def _download_to_end(server, value: bytes, size: int | None, crc: int, unused: int | None = None) -> list[bytes]:
    server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, size)))
    segs = chunks(value)
    for k, data in enumerate(segs, 1):
        server.serve(segment(k, data, last=k == len(segs)))
    return server.serve(encode_sdo_request(SdoBlockEnd(-len(value) % 7 if unused is None else unused, crc)))


def test_a_wrong_crc_is_aborted_0x05040004_and_nothing_written(server, store):
    value = b"a note of some length"
    resp = _download_to_end(server, value, len(value), block_crc(value) ^ 1)
    assert [abort_of(r) for r in resp] == [(NOTE, 0, Abort.CRC)]
    assert store.get(NOTE) == FT_CALIBRATION_NOTE_DEFAULT
    assert server.serve(encode_sdo_request(SdoBlockEndResponse())) == [
        encode_sdo_response(SdoAbortMessage(0, 0, Abort.BAD_COMMAND))]  # the transfer is over


def test_without_crc_support_the_crc_is_not_checked(server, store):
    server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, 9, crc=False)))
    server.serve(segment(1, b"ninebyte"[:7]))
    assert server.serve(segment(2, b"s!", last=True)) == [encode_sdo_response(SdoBlockAck(2, 127))]
    assert server.serve(encode_sdo_request(SdoBlockEnd(5, 0))) == [encode_sdo_response(SdoBlockEndResponse())]
    assert store.get(NOTE) == "ninebyts!"


def test_a_size_the_data_do_not_match_is_aborted(server, store):
    value = b"fourteen bytes"
    assert abort_of(_download_to_end(server, value, 13, block_crc(value))[0]) == (NOTE, 0, Abort.LENGTH_MISMATCH)
    server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, 3)))
    assert server.serve(segment(1, b"1234567")) == []
    assert abort_of(server.serve(segment(2, b"8"))[0]) == (NOTE, 0, Abort.LENGTH_TOO_HIGH)
    assert store.get(NOTE) == FT_CALIBRATION_NOTE_DEFAULT


@pytest.mark.parametrize("seqno", [0, 5])
def test_a_sequence_number_outside_the_block_is_aborted_0x05040003(store, seqno):
    server = SdoServer(store, block_size=4)
    server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, 40)))
    assert abort_of(server.serve(segment(seqno, b"x" * 7))[0]) == (NOTE, 0, Abort.SEQUENCE)


@pytest.mark.parametrize("index, code", [(0x1008, Abort.READ_ONLY), (0x5FFF, Abort.NO_OBJECT)])
def test_a_block_download_to_a_const_or_missing_object_is_aborted_at_its_initiate(server, index, code):
    resp = server.serve(encode_sdo_request(SdoBlockDownloadInitiate(index, 0, 20)))
    assert [abort_of(r) for r in resp] == [(index, 0, code)]


def test_the_value_is_checked_as_written_at_the_end(server):
    value = "caf\u00e9".encode("latin-1")  # not ASCII: a VISIBLE_STRING refuses it
    assert abort_of(_download_to_end(server, value, len(value), block_crc(value))[0])[2] == Abort.LENGTH_MISMATCH


def test_an_abort_inside_the_blocks_ends_the_download(server, store):
    server.serve(encode_sdo_request(SdoBlockDownloadInitiate(NOTE, 0, 30)))
    server.serve(segment(1, b"1234567"))
    assert server.serve(encode_sdo_request(SdoAbortMessage(NOTE, 0, Abort.TIMEOUT))) == []
    assert server.serve(encode_sdo_request(SdoBlockUploadInitiate(NOTE, 0, 127, pst=30)))[0][0] == 0x41  # idle
    assert store.get(NOTE) == FT_CALIBRATION_NOTE_DEFAULT


def test_server_block_size_is_checked():
    with pytest.raises(ValueError, match="blksize must be 1..127, got 128"):
        SdoServer(ObjectStore(ft_dictionary(), FT_NID), block_size=128)


# --------------------------------------------------------------------------- server: upload

def test_block_upload_frame_by_frame(server):
    name = b"LWA3-sim F/T sensor"  # 0x1008: 19 bytes, 3 segments
    assert server.serve(bytes.fromhex("a40810007f000000")) == [bytes.fromhex("c608100013000000")]
    block = server.serve(bytes.fromhex("a300000000000000"))
    assert block == [b"\x01LWA3-si", b"\x02m F/T s", b"\x83ensor\0\0"]
    assert server.serve(bytes.fromhex("a2037f0000000000")) == [struct.pack("<BH", 0xC1 | 2 << 2, block_crc(name))
                                                               + bytes(5)]
    assert server.serve(bytes.fromhex("a100000000000000")) == []  # end response: done, no answer
    assert server.serve(bytes.fromhex("a300000000000000"))[0][0] == 0x80  # nothing to start any more


def test_block_upload_in_blocks_with_a_lost_segment_resent_from_the_last_acknowledged(server, store):
    value = b"0123456789abcdefghijklmnopqrstuvwxyz!"  # 37 bytes: 6 segments
    store.set(NOTE, 0, value.decode())
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(NOTE, 0, 4)))
    first = server.serve(encode_sdo_request(SdoBlockUploadStart()))
    assert [f[0] for f in first] == [1, 2, 3, 4]
    again = server.serve(encode_sdo_request(SdoBlockAck(1, 4)))  # segment 2 lost: 1 acknowledged
    assert again[0] == b"\x01" + value[7:14] and [f[0] for f in again] == [1, 2, 3, 4]
    rest = server.serve(encode_sdo_request(SdoBlockAck(4, 3)))  # the next block of 3: only one left
    assert rest == [b"\x81" + value[35:] + bytes(5)]
    end = encode_sdo_response(SdoBlockEnd(5, block_crc(value)))
    assert server.serve(encode_sdo_request(SdoBlockAck(1, 127))) == [end]


def test_an_empty_value_is_one_empty_segment(server, store):
    store.set(NOTE, 0, "")
    assert server.serve(encode_sdo_request(SdoBlockUploadInitiate(NOTE, 0, 127))) == [
        encode_sdo_response(SdoBlockUploadResponse(NOTE, 0, size=0))]
    assert server.serve(encode_sdo_request(SdoBlockUploadStart())) == [bytes([0x81]) + bytes(7)]
    assert server.serve(encode_sdo_request(SdoBlockAck(1, 127))) == [encode_sdo_response(SdoBlockEnd(7, 0))]


@pytest.mark.parametrize("blksize", [0, 128])
def test_an_invalid_block_size_is_aborted_0x05040002(server, blksize):
    req = bytes([0xA4, 0x08, 0x10, 0, blksize, 0, 0, 0])
    assert [abort_of(r) for r in server.serve(req)] == [(0x1008, 0, Abort.BLOCK_SIZE)]
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 2)))
    server.serve(encode_sdo_request(SdoBlockUploadStart()))
    ack = bytes([0xA2, 2, blksize]) + bytes(5)
    assert [abort_of(r) for r in server.serve(ack)] == [(0x1008, 0, Abort.BLOCK_SIZE)]


def test_an_ackseq_past_the_segments_sent_is_aborted_0x05040003(server):
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 2)))
    server.serve(encode_sdo_request(SdoBlockUploadStart()))
    assert abort_of(server.serve(encode_sdo_request(SdoBlockAck(3, 2)))[0]) == (0x1008, 0, Abort.SEQUENCE)


def test_block_frames_out_of_place_are_aborted_0x05040001(server):
    assert abort_of(server.serve(encode_sdo_request(SdoBlockUploadStart()))[0])[2] == Abort.BAD_COMMAND
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 2)))
    assert abort_of(server.serve(encode_sdo_request(SdoBlockAck(0, 2)))[0]) == (0x1008, 0, Abort.BAD_COMMAND)
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 2)))
    server.serve(encode_sdo_request(SdoBlockUploadStart()))
    assert abort_of(server.serve(encode_sdo_request(SdoBlockUploadStart()))[0]) == (0x1008, 0, Abort.BAD_COMMAND)


@pytest.mark.parametrize("pst, first", [(19, 0x41), (18, 0xC6), (0, 0xC6)])
def test_protocol_switch_at_or_below_the_threshold(server, pst, first):
    """0x1008 is 19 bytes: a segmented upload (0x41) when pst >= 19, else blocks."""
    assert server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 127, pst=pst)))[0][0] == first


def test_handle_refuses_a_request_answered_by_a_block(server):
    server.serve(encode_sdo_request(SdoBlockUploadInitiate(0x1008, 0, 127)))
    with pytest.raises(ValueError, match="answered by 3 frames .* serve"):
        server.handle(encode_sdo_request(SdoBlockUploadStart()))


# --------------------------------------------------------------------------- node: frames, timeout

@pytest.fixture
def joint():
    j = JointNode(3, JointParams(), JointIO(), period_ns=MS)
    j.power_on(0)
    return j


def test_a_node_sends_the_whole_block_for_one_request(joint):
    assert [f.data[0] for f in joint.handle(0x603, bytes.fromhex("a408100002000000"), 0)] == [0xC6]
    block = joint.handle(0x603, encode_sdo_request(SdoBlockUploadStart()), 0)
    assert [(f.cob_id, f.data[0]) for f in block] == [(0x583, 1), (0x583, 0x82)]  # "lwa3 joint 3": 2 segments


def test_the_former_block_requests_are_now_served(joint):
    """The frames that were aborted 0x05040001 before block transfer (the test this replaces):
    a block download of 2 bytes to 0x1017 and a block upload of it with blksize 2."""
    frames = joint.handle(0x603, bytes([0xC6, 0x17, 0x10, 0]) + u32(2), 0)
    assert [bytes(f.data) for f in frames] == [bytes.fromhex("a41710007f000000")]
    assert joint.handle(0x603, segment(1, b"\x2c\x01", last=True), 0)[0].data[:2] == bytes([0xA2, 1])
    end = struct.pack("<BH", 0xC1 | 5 << 2, block_crc(b"\x2c\x01")) + bytes(5)
    assert joint.handle(0x603, end, 0)[0].data[0] == 0xA1
    assert joint.store.get(0x1017) == 300
    frames = joint.handle(0x603, bytes([0xA4, 0x17, 0x10, 0]) + u32(2), 0)
    assert [bytes(f.data) for f in frames] == [bytes.fromhex("c617100002000000")]


@pytest.mark.parametrize("realtime", [True, False])
def test_a_silent_client_is_aborted_0x05040000_after_1_s_in_real_time(realtime):
    j = JointNode(3, JointParams(), JointIO(), period_ns=MS, realtime=realtime)
    j.power_on(0)
    j.handle(0x603, encode_sdo_request(SdoBlockDownloadInitiate(0x1017, 0, 20)), 10 * MS)
    j.handle(0x603, segment(1, b"1234567"), 20 * MS)

    def aborts(now):
        return [abort_of(bytes(f.data)) for f in j.tick(now) if f.cob_id == 0x583]
    assert aborts(1019 * MS) == []
    assert aborts(1020 * MS) == ([(0x1017, 0, Abort.TIMEOUT)] if realtime else [])
    # idle again in real time: an upload initiate is one (in lock-step it is still a segment)
    answer = j.handle(0x603, bytes.fromhex("4017100000000000"), 1021 * MS)
    assert [f.data[0] for f in answer] == ([0x4B] if realtime else [])
    assert aborts(5000 * MS) == []


# --------------------------------------------------------------------------- our client, our server

def run(transfer, server, drop=lambda frame, k: False):
    """Drive a client transfer against a server; ``drop(frame, k)``: the k-th frame either way is lost."""
    k = 0
    queue = [transfer.first()]
    while queue:
        req = queue.pop(0)
        k += 1
        if drop(req, k):
            continue
        for resp in server.serve(req):
            k += 1
            if drop(resp, k):
                continue
            queue += transfer.respond(resp)
    assert transfer.done
    return transfer.result


@settings(max_examples=40, deadline=None)
@given(text=st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=1200),
       blksize=st.integers(1, 127), crc=st.booleans())
def test_our_client_against_our_server_any_length_and_block_size(text, blksize, crc):
    store = ObjectStore(ft_dictionary(), FT_NID)
    server = SdoServer(store, block_size=blksize)
    run(BlockDownloadTransfer(NOTE, 0, text.encode(), crc=crc), server)
    assert store.get(NOTE) == text
    assert run(BlockUploadTransfer(NOTE, 0, blksize=blksize, crc=crc), server) == text.encode()


def test_a_lost_segment_either_way_is_resent_and_the_data_arrive_whole(store):
    value = bytes(range(48, 48 + 75)) * 4  # 300 bytes
    server = SdoServer(store, block_size=10)
    lost = []

    def drop_every_13th_segment(frame, k):
        """a segment inside a block (without c, before the block's last, seqno 10: the loss
        of one of those is found only by the timeout, CiA 301)"""
        if k % 13 == 0 and 1 <= frame[0] < 10:
            lost.append(k)
            return True
        return False
    run(BlockDownloadTransfer(NOTE, 0, value), server, drop_every_13th_segment)
    assert store.get(NOTE) == value.decode()
    down = len(lost)
    assert run(BlockUploadTransfer(NOTE, 0, blksize=10), server, drop_every_13th_segment) == value
    assert down >= 3 and len(lost) - down >= 3


def test_our_client_aborts_0x05040004_on_a_wrong_crc_from_the_server(store):
    server = SdoServer(store)
    t = BlockUploadTransfer(0x1008, 0)
    reqs = t.respond(server.serve(t.first())[0])
    block = server.serve(reqs[0])
    for frame in block:
        reqs = t.respond(frame)
    end = server.serve(reqs[0])[0]
    bad = end[:1] + bytes([end[1] ^ 0xFF]) + end[2:]
    with pytest.raises(SdoAbortError) as e:
        t.respond(bad)
    assert e.value.code == Abort.CRC and t.local_abort == Abort.CRC
    assert decode_sdo_request(t.abort_request(t.local_abort)) == SdoAbortMessage(0x1008, 0, Abort.CRC)


def test_our_client_refuses_a_block_size_outside_1_to_127():
    t = BlockDownloadTransfer(NOTE, 0, b"x" * 20)
    with pytest.raises(SdoAbortError) as e:
        t.respond(bytes([0xA4, 0x04, 0x21, 0, 0, 0, 0, 0]))
    assert e.value.code == Abort.BLOCK_SIZE == t.local_abort
    with pytest.raises(ValueError, match="blksize must be 1..127, got 200"):
        BlockUploadTransfer(NOTE, 0, blksize=200)


def test_a_server_abort_is_raised_as_is(server):
    t = BlockDownloadTransfer(0x1008, 0, b"x" * 20, node_id=FT_NID)
    with pytest.raises(SdoAbortError) as e:
        t.respond(server.serve(t.first())[0])
    assert e.value.code == Abort.READ_ONLY and e.value.node_id == FT_NID and t.local_abort is None


class _ServerLink:
    """A link from :class:`SdoClient` to one of our servers, frame by frame, that may lose or
    alter the server's frames (``mangle(frame) -> frame or None``); what the client sent is kept."""

    def __init__(self, server: SdoServer, mangle=lambda frame: frame):
        self.server, self.mangle, self.sent, self.now = server, mangle, [], 0
        self.client = None

    def send(self, frame) -> None:
        self.sent.append(bytes(frame.data))
        for resp in self.server.serve(frame.data):
            resp = self.mangle(resp)
            if resp is not None:
                self.client.on_response(FT_NID, resp)

    def clock(self) -> int:
        return self.now

    def lose(self, nodes):
        return tuple(nodes)

    def wait(self, timeout_s: float) -> None:
        self.now += int(timeout_s * 1e9) or 1


def _client(link):
    client = SdoClient(link, link.wait, 0.1)
    link.client = client
    return client


def test_sdo_client_tells_the_server_what_it_found_wrong(store):
    """A CRC that does not match: our client sends the abort 0x05040004, then raises."""
    def bad_crc(frame):
        return frame[:1] + bytes([frame[1] ^ 0xFF]) + frame[2:] if frame[0] & 0xE3 == 0xC1 else frame
    link = _ServerLink(SdoServer(store), bad_crc)
    with pytest.raises(SdoAbortError) as e:
        _client(link).read(FT_NID, 0x1008, block=True)
    assert e.value.code == Abort.CRC and e.value.node_id == FT_NID
    assert decode_sdo_request(link.sent[-1]) == SdoAbortMessage(0x1008, 0, Abort.CRC)


def test_the_last_segment_of_a_block_lost_ends_in_the_timeout(store):
    """Only a block's last sequence number (or c) makes the receiver acknowledge: its loss is
    found by the client's timeout, which aborts 0x05040000 (CiA 301)."""
    link = _ServerLink(SdoServer(store), lambda frame: None if frame[0] == 0x83 else frame)
    with pytest.raises(NodeTimeout, match="no SDO answer within 100 ms for 0x1008:00"):
        _client(link).read(FT_NID, 0x1008, block=True)
    assert decode_sdo_request(link.sent[-1]) == SdoAbortMessage(0x1008, 0, Abort.TIMEOUT)


# --------------------------------------------------------------------------- through ArmDriver

@pytest.fixture
def rig():
    scen = load_scenario("lwa3-sinusoid")
    arm = SimArm(scen, lockstep=True)
    sim_bus, bus = open_bus("virtual:sdo-block"), open_bus("virtual:sdo-block")
    runner = SimRunner(sim_bus, arm).start()
    drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns, lockstep=True,
                    boot_timeout_s=3.0)
    yield drv, arm
    runner.stop()
    sim_bus.shutdown()
    bus.shutdown()


def test_arm_driver_block_transfers_between_cycles_leave_the_cycles_as_they_were(rig):
    drv, arm = rig
    drv.bring_up()
    tau = arm.plant.gravity_torque()
    note = ("calibration certificate 4711, 2026-12-22, matrix rev C; " * 20).encode()  # 1160 bytes: 2 blocks
    for k in range(30):
        drv.sync()
        st = drv.collect()
        assert not st.missing
        drv.send_torques(tau)
        if k == 10:
            assert drv.sdo_read(FT_NID, 0x1008, block=True) == b"LWA3-sim F/T sensor"
            assert drv.sdo_read(3, 0x1008, block=True, pst=32) == b"lwa3 joint 3"  # switched: segmented
            drv.sdo_write(FT_NID, NOTE, 0, note, block=True)
            assert drv.sdo_read(FT_NID, NOTE, block=True) == note
            with pytest.raises(SdoAbortError) as e:
                drv.sdo_write(3, 0x1008, 0, note, block=True)
            assert e.value.code == Abort.READ_ONLY and e.value.node_id == 3
    assert arm.ft.store.get(NOTE) == note.decode()
    assert drv.stats.deadline_misses == 0 and drv.stats.cycles == 30 and drv.stats.stale_uses == 0


# --------------------------------------------------------------------------- canopen

def _sim(channel: str):
    arm = SimArm(load_scenario("lwa3-sinusoid"), lockstep=True)
    sim_bus = open_bus(f"virtual:{channel}")
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    return arm, net, lambda: (net.disconnect(), runner.stop(), sim_bus.shutdown())


@pytest.fixture
def canopen_master():
    arm, net, close = _sim("sdo-block-canopen")
    node = canopen.RemoteNode(FT_NID, str(EDS_DIR / "ft_sensor.eds"))
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    yield node, arm
    close()


def _canopen_block_write(node, index: int, data: bytes, crc: bool) -> None:
    with node.sdo.open(index, 0, "wb", buffering=0, size=len(data), block_transfer=True,
                       request_crc_support=crc) as fp:
        pos = 0
        while pos < len(data):
            pos += fp.write(data[pos:pos + 7])


def _canopen_block_read(node, index: int, crc: bool) -> bytes:
    with node.sdo.open(index, 0, "rb", buffering=0, block_transfer=True, request_crc_support=crc) as fp:
        return fp.read()


@pytest.mark.parametrize("crc", [True, False])
def test_canopen_block_transfer_against_our_node(canopen_master, crc):
    node, arm = canopen_master
    assert _canopen_block_read(node, 0x1008, crc) == b"LWA3-sim F/T sensor"
    note = bytes(range(32, 127)) * 10  # 950 bytes: 136 segments, two blocks of canopen's 127
    _canopen_block_write(node, NOTE, note, crc)
    assert arm.ft.store.get(NOTE) == note.decode()
    assert _canopen_block_read(node, NOTE, crc) == note
    assert node.sdo[NOTE].raw == note.decode()  # and segmented as before
    with pytest.raises(canopen.SdoAbortedError) as e:
        _canopen_block_write(node, 0x1008, note, crc)
    assert e.value.code == Abort.READ_ONLY


def test_canopen_block_read_of_a_joints_objects(canopen_master):
    node, arm = canopen_master
    joint = canopen.RemoteNode(3, str(EDS_DIR / "lwa3_joint.eds"))
    node.network.add_node(joint)
    joint.sdo.RESPONSE_TIMEOUT = 2.0
    assert _canopen_block_read(joint, 0x1008, True) == b"lwa3 joint 3"
    assert _canopen_block_read(joint, 0x1000, True) == arm.joints[2].store.read(0x1000, 0)


class _CanopenServerLink:
    """Our client's link to canopen's ``LocalNode`` (its SDO server) on the in-process bus."""

    def __init__(self, channel: str, nid: int):
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=channel)
        self.local = canopen.LocalNode(nid, str(EDS_DIR / "ft_sensor.eds"))
        self.net.add_node(self.local)
        self.bus = open_bus(f"virtual:{channel}")
        self.client = None

    def send(self, frame) -> None:
        self.bus.send(can.Message(arbitration_id=frame.cob_id, data=frame.data, is_extended_id=False))

    def clock(self) -> int:
        return time.monotonic_ns()

    def lose(self, nodes):
        return tuple(nodes)

    def wait(self, timeout_s: float) -> None:
        msg = self.bus.recv(timeout_s)
        if msg is not None and msg.arbitration_id == 0x580 + self.local.id:
            self.client.on_response(self.local.id, bytes(msg.data))

    def close(self) -> None:
        self.bus.shutdown()
        self.net.disconnect()


def test_our_client_against_canopens_server_without_block_transfer():
    """canopen's LocalNode switches a block upload to a segmented one (CiA 301 allows it) and
    aborts a block download 0x05040001: our client follows the first and raises the second."""
    link = _CanopenServerLink("sdo-block-local", 21)
    try:
        client = SdoClient(link, link.wait, 2.0)
        link.client = client
        link.local.sdo[0x1008].raw = "a canopen LocalNode"
        assert client.read(21, 0x1008, block=True) == b"a canopen LocalNode"
        with pytest.raises(SdoAbortError) as e:
            client.write(21, NOTE, 0, b"x" * 30, block=True)
        assert e.value.code == Abort.BAD_COMMAND and e.value.node_id == 21
    finally:
        link.close()
