"""SDO server and client transfers against an object store, including every abort path."""
from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from drivers.protocol import codec as c
from drivers.errors import SdoAbortError
from drivers.protocol.od import ObjectStore, joint_dictionary
from drivers.protocol.constants import Abort
from drivers.protocol.sdo import DownloadTransfer, SdoServer, UploadTransfer


def run(transfer, server):
    req = transfer.first()
    while req is not None:
        req = transfer.step(server.handle(req))
    return transfer.result


@pytest.fixture
def server():
    return SdoServer(ObjectStore(joint_dictionary(), 2))


def test_upload_expedited_and_segmented(server):
    assert run(UploadTransfer(0x6091, 1), server) == (160).to_bytes(4, "little")
    assert run(UploadTransfer(0x1008, 0), server) == b"LWA3-sim joint"


def test_download_expedited(server):
    run(DownloadTransfer(0x1017, 0, (20).to_bytes(2, "little")), server)
    assert server.objects.get(0x1017) == 20


@pytest.mark.parametrize("index,sub,value,code", [
    (0x6041, 0, b"\0\0", Abort.READ_ONLY),
    (0x7777, 0, b"\0", Abort.NO_OBJECT),
    (0x1018, 7, b"\0\0\0\0", Abort.NO_SUBINDEX),
    (0x1017, 0, b"\0\0\0\0", Abort.LENGTH_TOO_HIGH),
    (0x6072, 0, (2000).to_bytes(2, "little"), Abort.VALUE_TOO_HIGH),
    (0x1008, 0, b"x" * 9, Abort.READ_ONLY),  # segmented download to a const object
])
def test_download_aborts(server, index, sub, value, code):
    with pytest.raises(SdoAbortError) as e:
        run(DownloadTransfer(index, sub, value, node_id=2), server)
    assert e.value.code == code and e.value.node_id == 2


def test_toggle_error_aborts(server):
    assert server.handle(c.encode_sdo_request(c.SdoInitiateUpload(0x1008, 0)))[0] == 0x41
    resp = server.handle(c.encode_sdo_request(c.SdoUploadSegmentRequest(1)))  # wrong toggle
    assert c.decode_sdo_response(resp) == c.SdoAbortMessage(0x1008, 0, Abort.TOGGLE)


def test_bad_command_specifier(server):
    resp = server.handle(bytes.fromhex("E000100000000000"))
    assert c.decode_sdo_response(resp).code == Abort.BAD_COMMAND
    resp = server.handle(bytes.fromhex("4000"))  # short frame
    assert c.decode_sdo_response(resp).code == Abort.BAD_COMMAND
    # a segment without an initiate
    resp = server.handle(c.encode_sdo_request(c.SdoUploadSegmentRequest(0)))
    assert c.decode_sdo_response(resp).code == Abort.BAD_COMMAND


def test_server_timeout_abort(server):
    server.handle(c.encode_sdo_request(c.SdoInitiateUpload(0x1008, 0)))
    resp = server.abort_transfer()
    assert c.decode_sdo_response(resp) == c.SdoAbortMessage(0x1008, 0, Abort.TIMEOUT)
    assert server.abort_transfer() is None


def test_client_abort_request():
    t = UploadTransfer(0x1008, 0)
    assert c.decode_sdo_request(t.abort_request(Abort.TIMEOUT)) == c.SdoAbortMessage(0x1008, 0, Abort.TIMEOUT)


@given(st.binary(min_size=0, max_size=8))
def test_server_answers_any_frame_with_one_response(data):
    srv = SdoServer(ObjectStore(joint_dictionary(), 2))
    resp = srv.handle(data)
    if resp is not None:
        assert len(resp) == 8
        c.decode_sdo_response(resp)
