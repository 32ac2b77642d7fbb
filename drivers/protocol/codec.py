"""The codec: every service's frames between typed values and bytes, in one namespace.

The codec lives in one module per service; this module gathers their public names so that
a user of several services (the master's cycle, the tests) reads ``codec.encode_sync``,
``codec.decode_joint_tpdo1_values`` and so on through one import, and so that a test may
replace one of them for the caller that looks it up here. Where each lives:

- :mod:`.frame`: the :class:`Frame` (COB-ID and data), CAN FD data lengths and padding
- :mod:`.datatypes`: the CiA 301 data types and one value's wire form
- :mod:`.nmt`: NMT node control and heartbeat frames (beside the NMT state machine)
- :mod:`.sync_emcy`: SYNC and EMCY frames, the SYNC counter
- :mod:`.sdo`: the typed SDO frames (beside the SDO server and client transfers)
- :mod:`.pdo`: the cyclic PDO frames and scales, their layouts derived from :mod:`.od`'s
  mappings, and the generic :class:`PdoLayout`

No I/O anywhere: every decoder raises only :class:`drivers.errors.ProtocolError` for data
that does not fit, every encoder raises it for a value that does not fit the wire type.
The one place a :class:`Frame` becomes a python-can message is ``drivers.bus.to_message``.
"""
from __future__ import annotations

from drivers.errors import ProtocolError
from drivers.protocol.datatypes import DataType, pack_value, unpack_value
from drivers.protocol.frame import FD_DATA_LENGTHS, Frame, fd_frame_length, fd_padded
from drivers.protocol.nmt import NmtMessage, decode_heartbeat, decode_nmt, encode_heartbeat, encode_nmt
from drivers.protocol.od import MappingEntry
from drivers.protocol.pdo import (
    FORCE_SCALE, FT_TORQUE_SCALE, POSITION_SCALE, VELOCITY_SCALE, FtForce, FtTorque, JointCommand, JointFeedback,
    JointStatus, PdoLayout, decode_fd_arm_rpdo, decode_fd_arm_tpdo, decode_fd_arm_tpdo_values, decode_ft_tpdo1,
    decode_ft_tpdo2, decode_joint_rpdo1, decode_joint_tpdo1, decode_joint_tpdo1_values, decode_joint_tpdo2,
    decode_packed_torques, encode_fd_arm_rpdo, encode_fd_arm_tpdo, encode_ft_tpdo1, encode_ft_tpdo2,
    encode_joint_rpdo1, encode_joint_tpdo1, encode_joint_tpdo2, encode_packed_torques, fd_arm_rpdo_length,
    fd_arm_tpdo_length, fd_arm_tpdo_status, joint_sample_counts, pack_pdo, position_from_counts, saturated_counts,
    torque_from_counts, unpack_pdo, velocity_from_counts,
)
from drivers.protocol.sdo import (
    ClientCommand, SdoAbortMessage, SdoDownloadResponse, SdoDownloadSegment, SdoDownloadSegmentResponse,
    SdoInitiateDownload, SdoInitiateUpload, SdoMessage, SdoUploadResponse, SdoUploadSegment,
    SdoUploadSegmentRequest, ServerCommand, decode_sdo_request, decode_sdo_response, encode_sdo_request,
    encode_sdo_response, sdo_mux,
)
from drivers.protocol.sync_emcy import (
    EmcyMessage, decode_emcy, decode_sync, encode_emcy, encode_sync, next_sync_counter,
)

__all__ = [
    "ProtocolError", "DataType", "pack_value", "unpack_value", "FD_DATA_LENGTHS", "Frame", "fd_frame_length",
    "fd_padded", "NmtMessage", "decode_heartbeat", "decode_nmt", "encode_heartbeat", "encode_nmt", "MappingEntry",
    "FORCE_SCALE", "FT_TORQUE_SCALE", "POSITION_SCALE", "VELOCITY_SCALE", "FtForce", "FtTorque", "JointCommand",
    "JointFeedback", "JointStatus", "PdoLayout", "decode_fd_arm_rpdo", "decode_fd_arm_tpdo",
    "decode_fd_arm_tpdo_values", "decode_ft_tpdo1", "decode_ft_tpdo2", "decode_joint_rpdo1", "decode_joint_tpdo1",
    "decode_joint_tpdo1_values", "decode_joint_tpdo2", "decode_packed_torques", "encode_fd_arm_rpdo",
    "encode_fd_arm_tpdo", "encode_ft_tpdo1", "encode_ft_tpdo2", "encode_joint_rpdo1", "encode_joint_tpdo1",
    "encode_joint_tpdo2", "encode_packed_torques", "fd_arm_rpdo_length", "fd_arm_tpdo_length", "fd_arm_tpdo_status",
    "joint_sample_counts", "pack_pdo", "position_from_counts", "saturated_counts", "torque_from_counts",
    "unpack_pdo", "velocity_from_counts", "ClientCommand", "SdoAbortMessage", "SdoDownloadResponse",
    "SdoDownloadSegment", "SdoDownloadSegmentResponse", "SdoInitiateDownload", "SdoInitiateUpload", "SdoMessage",
    "SdoUploadResponse", "SdoUploadSegment", "SdoUploadSegmentRequest", "ServerCommand", "decode_sdo_request",
    "decode_sdo_response", "encode_sdo_request", "encode_sdo_response", "sdo_mux", "EmcyMessage", "decode_emcy",
    "decode_sync", "encode_emcy", "encode_sync", "next_sync_counter",
]
