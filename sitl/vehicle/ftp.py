"""MAVLink FTP (FILE_TRANSFER_PROTOCOL): the vehicle has no file system to serve, so every
request is refused at once with a NAK, and a ground station falls back to the parameter
protocol instead of waiting for its FTP time-outs (MAVProxy's ``param`` module, MAVSDK's
FTP client, QGroundControl).

The reply is built the way PX4's server (``src/modules/mavlink/mavlink_ftp.cpp``) answers a
request it cannot serve: the request's 12-byte header with ``seq_number`` + 1, ``opcode``
RSP_NAK (129), ``req_opcode`` = the request's opcode, ``size`` 1 and ``data[0]`` = the error
code; ``session``, ``burst_complete`` and ``offset`` are echoed; the rest of the payload is
zeros (PX4 echoes the request's bytes; we send none of them back). The reply is addressed
to the sender (target system and component = its ids, network 0). Error codes, as PX4 would
give them for an empty, read-only file system with no open session:

- TerminateSession, ReadFile, WriteFile, BurstReadFile: ERR_INVALID_SESSION (4);
- ListDirectory, OpenFileRO, RemoveFile, RemoveDirectory, TruncateFile, Rename,
  CalcFileCRC32: ERR_FILE_NOT_FOUND (10);
- CreateFile, OpenFileWO, CreateDirectory: ERR_FILE_PROTECTED (9);
- anything else (ListDirectoryWithTime 16, unknown opcodes): ERR_UNKNOWN_COMMAND (7), which
  makes MAVSDK and MAVProxy retry a listing as plain ListDirectory.

None (0) and ResetSessions (2) are acknowledged (RSP_ACK, size 0): the first is a no-op
PX4 always ACKs, the second has no sessions to reset. A request for another system or
component gets no answer, and neither does a frame whose opcode is itself a reply (ACK or
NAK, >= 128): two vehicles never NAK each other's NAKs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from protocol.mavlink import M

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

PAYLOAD_LEN = 251  # FILE_TRANSFER_PROTOCOL.payload
#: seq_number u16, session, opcode, size, req_opcode, burst_complete, padding, offset u32
HEADER_LEN = 12

# opcodes (mavlink_ftp.h / the MAVLink FTP specification)
CMD_NONE = 0
CMD_TERMINATE_SESSION = 1
CMD_RESET_SESSIONS = 2
CMD_LIST_DIRECTORY = 3
CMD_OPEN_FILE_RO = 4
CMD_READ_FILE = 5
CMD_CREATE_FILE = 6
CMD_WRITE_FILE = 7
CMD_REMOVE_FILE = 8
CMD_CREATE_DIRECTORY = 9
CMD_REMOVE_DIRECTORY = 10
CMD_OPEN_FILE_WO = 11
CMD_TRUNCATE_FILE = 12
CMD_RENAME = 13
CMD_CALC_FILE_CRC32 = 14
CMD_BURST_READ_FILE = 15
RSP_ACK = 128
RSP_NAK = 129

# error codes
ERR_FAIL = 1
ERR_FAIL_ERRNO = 2
ERR_INVALID_DATA_SIZE = 3
ERR_INVALID_SESSION = 4
ERR_NO_SESSIONS_AVAILABLE = 5
ERR_EOF = 6
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_EXISTS = 8
ERR_FILE_PROTECTED = 9
ERR_FILE_NOT_FOUND = 10

ACKED = frozenset({CMD_NONE, CMD_RESET_SESSIONS})
ERROR_OF = {
    CMD_TERMINATE_SESSION: ERR_INVALID_SESSION,
    CMD_READ_FILE: ERR_INVALID_SESSION,
    CMD_WRITE_FILE: ERR_INVALID_SESSION,
    CMD_BURST_READ_FILE: ERR_INVALID_SESSION,
    CMD_LIST_DIRECTORY: ERR_FILE_NOT_FOUND,
    CMD_OPEN_FILE_RO: ERR_FILE_NOT_FOUND,
    CMD_REMOVE_FILE: ERR_FILE_NOT_FOUND,
    CMD_REMOVE_DIRECTORY: ERR_FILE_NOT_FOUND,
    CMD_TRUNCATE_FILE: ERR_FILE_NOT_FOUND,
    CMD_RENAME: ERR_FILE_NOT_FOUND,
    CMD_CALC_FILE_CRC32: ERR_FILE_NOT_FOUND,
    CMD_CREATE_FILE: ERR_FILE_PROTECTED,
    CMD_OPEN_FILE_WO: ERR_FILE_PROTECTED,
    CMD_CREATE_DIRECTORY: ERR_FILE_PROTECTED,
}


def reply_payload(request: bytes | list[int]) -> list[int] | None:
    """The 251-byte reply payload to a request payload (module docstring); None when the
    request is itself a reply (opcode >= 128) and gets no answer."""
    req = bytes(request)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\0")  # MAVLink 2 trims zeros
    opcode = req[3]
    if opcode >= RSP_ACK:
        return None
    seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
    out = bytearray(PAYLOAD_LEN)
    out[0:2] = seq.to_bytes(2, "little")
    out[2] = req[2]  # session
    out[5] = opcode  # req_opcode
    out[6] = req[6]  # burst_complete
    out[8:12] = req[8:12]  # offset
    if opcode in ACKED:
        out[3] = RSP_ACK  # size 0
    else:
        out[3] = RSP_NAK
        out[4] = 1  # size
        out[HEADER_LEN] = ERROR_OF.get(opcode, ERR_UNKNOWN_COMMAND)
    return list(out)


def answer(v: Airframe, msg):
    """The FILE_TRANSFER_PROTOCOL answer to ``msg`` (None: nothing to answer): a NAK (or
    the ACK of a no-op) addressed to the sender."""
    if msg.target_system not in (0, v.sysid) or msg.target_component not in (0, v.compid):
        return None
    payload = reply_payload(msg.payload)
    if payload is None:
        return None
    return M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(),
                                                    msg.get_srcComponent(), payload)


__all__ = ["answer", "reply_payload", "RSP_ACK", "RSP_NAK", "ERROR_OF", "ACKED",
           "ERR_INVALID_SESSION", "ERR_FILE_NOT_FOUND", "ERR_FILE_PROTECTED",
           "ERR_UNKNOWN_COMMAND"]
