"""The local bus wire format: the one place that knows the bytes (used by `bus` and `hub`, nobody else).

One AF_UNIX SOCK_SEQPACKET message per packet, little endian. Every packet after the handshake starts
with the same 24-byte header:

    u32 arbitration id | u8 flags | u8 dlc | u8 data length | u8 kind | u64 seq | u64 aux | data

kind:
    FRAME   a CAN frame, both directions. node -> hub: seq = aux = 0. hub -> node: seq = the hub's
            total-order sequence number, aux = the receiver's cumulative count of frames the hub dropped
            for it before this one (its queue was full; like SocketCAN's SO_RXQ_OVFL counter)
    CREDIT  node -> hub, no data: aux = the number of frames this node has read so far (cumulative); the
            hub counts a receiver's queue as (frames accepted for it) - (its last credit)
    BYE     node -> hub, no data: the node closes; every packet it sent before this one is delivered
    FRAME_AT  hub -> a bulk node only (HELLO flag H_BULK, the recorder): a FRAME followed by u64 the
            CLOCK_REALTIME ns at which the hub queued it for that node (its data length says where the
            stamp starts): the hub holds a bulk node's frames for up to BULK_WINDOW_NS, or MAX_BURST
            frames, and sends them as one burst, so the socket's receive stamp would be the burst's
    LINK    direct mode (see below). node -> hub: aux = a peer's node number: "from here on I deliver my
            frames to that peer myself"; hub -> node: aux = the sender's node number, in that sender's
            place in the hub's order (every frame of it the hub forwarded to this node came before).
            On a direct connection between two nodes: the first packet, aux = the connecting node's
            number, flags 0x02 if it takes FD frames, data = u32 its rx_queue
flags: 0x01 extended id, 0x02 FD, 0x04 BRS, 0x08 ESI, 0x10 error frame, 0x20 remote frame,
       0x40 echo of the receiver's own frame (set by the hub)

A burst: one packet may carry up to MAX_BURST FRAME packets back to back (header + data each), in bus
order, in both directions and on direct connections: a node's frames sent at once (`LocalBus.send_burst`,
e.g. a lockstep tick's TIME + SYNC) cost one send, one hub wake-up and one write per receiver instead of
one per frame. The hub gives each frame of it its own seq and drop count, as if sent one by one; a burst
to a receiver holds only the frames that receiver gets. Control packets (CREDIT, BYE, LINK) stand alone.

Handshake (the first packet of a connection, node -> hub):
    HELLO   b"HILB" | u16 version | u16 flags | u32 pid | u32 rx_queue | u8 len(name) | u8 len(run_id)
            | name (UTF-8) | run_id (UTF-8) [| u8 len(address) | address: direct mode only]
            flags: 0x01 receive own frames, 0x02 FD frames, 0x04 query (no node: the hub answers the
            list of nodes on the channel and closes), 0x08 direct (the node listens on `address`, an
            abstract AF_UNIX SOCK_SEQPACKET address, for frames the other direct nodes send it themselves),
            0x10 bulk (frames in bursts of FRAME_AT, see above; never with direct; a hub that does not
            know the flag sends plain FRAMEs, which a bulk node reads all the same)
    ACK     b"HILB" | u16 version | u16 status | u32 node number | u64 last seq   (same layout in every
            version, so a node always learns a version mismatch in words); status: 0 ok, 1 other
            version, 2 malformed hello
    NODES   after the ACK of a query: JSON list of `NodeInfo` dicts
    PEERS   after the ACK of a direct node: JSON list of [node number, address (hex), takes FD, rx_queue] of the
            other direct nodes, which the new node connects to (one packet, any size)

Direct mode (what vcan does inside the kernel): a direct node sends each frame to every direct peer's
socket itself, then to the hub, which forwards it only to the nodes the sender does not reach itself
(its LINKs), with the total-order seq; a direct frame carries seq 0 and aux = the sender's count of
frames it dropped for this receiver (its connection to it was full).
"""

from __future__ import annotations

import json
import struct
from dataclasses import asdict, dataclass

VERSION = 4  # 4: bursts
MAGIC = b"HILB"

HEADER = struct.Struct("<IBBBBQQ")
HEADER_SIZE = HEADER.size  # 24
MAX_DATA = 64
MAX_PACKET = HEADER_SIZE + MAX_DATA
MAX_BURST = 64  # frames in one packet, at most
MAX_BURST_PACKET = MAX_BURST * MAX_PACKET  # the receive size of every socket of the local bus
_SEQ_AUX = struct.Struct("<QQ")
_FLAGS_AT, _LEN_AT, _KIND_AT, _SEQ_AT = 4, 6, 7, 8  # byte offsets inside HEADER (used only in this module)

FRAME, CREDIT, BYE, LINK, FRAME_AT = 0, 1, 2, 3, 4
_STAMP = struct.Struct("<Q")
STAMP_SIZE = _STAMP.size
#: how long the hub holds a bulk node's frames at most before it sends them (one burst instead of one
#: packet, one send and one receiver wake-up per frame: the recorder's reception of ch6_case_ii's ~6k
#: frames/s was a syscall and a GIL hand-over per frame). 3 ms: lockstep ch5_fig5_4 (tools.bench.bench_lockstep,
#: 3 runs, load 3-4) 1.84x real time (1 ms 1.72x, without bulk 1.52x); 10 ms slowed it to 0.87x (twice, not
#: understood yet: larger clumps of recorder work beside the two nodes on 2 CPUs?)
BULK_WINDOW_NS = 3_000_000
F_EXT, F_FD, F_BRS, F_ESI, F_ERR, F_RTR, F_ECHO = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40

_HELLO = struct.Struct("<4sHHIIBB")
_VERSION_PREFIX = struct.Struct("<4sH")
ACK = struct.Struct("<4sHHIQ")
ACK_SIZE = ACK.size
H_RECV_OWN, H_FD, H_QUERY, H_DIRECT, H_BULK = 0x01, 0x02, 0x04, 0x08, 0x10
ST_OK, ST_VERSION, ST_MALFORMED = 0, 1, 2
MAX_NAME = 255  # bytes of UTF-8, name and run id each
MAX_ADDRESS = 100  # bytes of an abstract socket address (sun_path is 108)
MAX_HELLO = _HELLO.size + 2 * MAX_NAME + 1 + MAX_ADDRESS
MAX_RX_QUEUE = 2**32 - 1


class WireError(ValueError):
    """A packet that does not follow this format."""


# --- frames ----------------------------------------------------------------------------------------------


def pack_frame(arbitration_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    """node -> hub frame packet (the caller has validated the frame)."""
    return HEADER.pack(arbitration_id, flags, dlc, len(data), FRAME, 0, 0) + data


def unpack_frame(pkt: bytes) -> tuple[int, int, int, int, bytes, int, int]:
    """(kind, arbitration id, flags, dlc, data, seq, aux) of a packet; WireError if it is too short."""
    if len(pkt) < HEADER_SIZE:
        raise WireError(f"short packet of {len(pkt)} bytes")
    arb, flags, dlc, length, kind, seq, aux = HEADER.unpack_from(pkt)
    return kind, arb, flags, dlc, pkt[HEADER_SIZE:HEADER_SIZE + length], seq, aux


def split_burst(pkt: bytes) -> list[bytes]:
    """The FRAME (or FRAME_AT) packets of a packet (one, or a burst's); WireError if it is short or a
    burst's lengths and kinds do not add up."""
    n = len(pkt)
    if n < HEADER_SIZE:
        raise WireError(f"short packet of {n} bytes")
    if HEADER_SIZE + pkt[_LEN_AT] >= n:
        return [pkt]  # the usual single packet: no copy (a short one is unpack_frame's to judge)
    out, at = [], 0
    while at < n:
        if at + HEADER_SIZE > n or pkt[at + _LEN_AT] > MAX_DATA:
            raise WireError(f"malformed burst of {n} bytes")
        kind = pkt[at + _KIND_AT]
        if kind == FRAME:
            end = at + HEADER_SIZE + pkt[at + _LEN_AT]
        elif kind == FRAME_AT:
            end = at + HEADER_SIZE + pkt[at + _LEN_AT] + STAMP_SIZE
        else:
            raise WireError(f"malformed burst of {n} bytes")
        if end > n:
            raise WireError(f"malformed burst of {n} bytes")
        out.append(pkt[at:end])
        at = end
    if len(out) > MAX_BURST:
        raise WireError(f"burst of {len(out)} frames (at most {MAX_BURST})")
    return out


def pack_control(kind: int, aux: int = 0, flags: int = 0) -> bytes:
    """A CREDIT, BYE or LINK packet."""
    return HEADER.pack(0, flags, 0, 0, kind, 0, aux)


def pack_link(number: int, fd_ok: bool, rx_queue: int) -> bytes:
    """The first packet on a direct connection: who connects, whether it takes FD frames, its queue."""
    return HEADER.pack(0, F_FD if fd_ok else 0, 4, 4, LINK, 0, number) + struct.pack("<I", rx_queue)


def direct_copy(pkt: bytes, dropped: int) -> bytes:
    """The copy of a node -> hub frame packet a direct sender sends a peer: seq 0, its drop count for it."""
    return pkt[:_SEQ_AT] + _SEQ_AUX.pack(0, dropped) + pkt[HEADER_SIZE:]


def peek(pkt: bytes) -> tuple[int, int, int]:
    """(kind, flags, aux) of a node -> hub packet, without copying; WireError if too short."""
    if len(pkt) < HEADER_SIZE:
        raise WireError(f"short packet of {len(pkt)} bytes")
    return pkt[_KIND_AT], pkt[_FLAGS_AT], _SEQ_AUX.unpack_from(pkt, _SEQ_AT)[1]


def restamp(pkt: bytes, seq: int, dropped: int, echo: bool = False) -> bytes:
    """The hub -> node copy of a node -> hub frame packet: sequence number, drop counter, echo flag."""
    head = pkt[:_FLAGS_AT] + bytes([pkt[_FLAGS_AT] | F_ECHO]) + pkt[_FLAGS_AT + 1:_SEQ_AT] if echo else pkt[:_SEQ_AT]
    return head + _SEQ_AUX.pack(seq, dropped) + pkt[HEADER_SIZE:]


def restamp_at(pkt: bytes, seq: int, dropped: int, t_ns: int, echo: bool = False) -> bytes:
    """`restamp` for a bulk node: a FRAME_AT packet carrying `t_ns` (CLOCK_REALTIME) after the data."""
    flags = pkt[_FLAGS_AT] | (F_ECHO if echo else 0)
    return (pkt[:_FLAGS_AT] + bytes([flags]) + pkt[_FLAGS_AT + 1:_KIND_AT] + bytes([FRAME_AT])
            + _SEQ_AUX.pack(seq, dropped) + pkt[HEADER_SIZE:HEADER_SIZE + pkt[_LEN_AT]] + _STAMP.pack(t_ns))


def stamp_of(part: bytes) -> int:
    """The hub's stamp of a FRAME_AT packet (one part of a burst)."""
    return _STAMP.unpack_from(part, HEADER_SIZE + part[_LEN_AT])[0]


# --- handshake -------------------------------------------------------------------------------------------


def _field(text: str, what: str) -> bytes:
    b = text.encode()
    if len(b) > MAX_NAME:
        raise WireError(f"{what} {text[:40]!r}... is longer than {MAX_NAME} bytes")
    return b


def pack_hello(flags: int, pid: int, rx_queue: int, name: str, run_id: str, version: int = VERSION,
               address: bytes = b"") -> bytes:
    n, r = _field(name, "node name"), _field(run_id, "run id")
    tail = b""
    if flags & H_DIRECT:
        if not 0 < len(address) <= MAX_ADDRESS:
            raise WireError(f"direct address of {len(address)} bytes (1..{MAX_ADDRESS})")
        tail = bytes([len(address)]) + address
    return _HELLO.pack(MAGIC, version, flags, pid, rx_queue, len(n), len(r)) + n + r + tail


def hello_version(pkt: bytes) -> int | None:
    """The version a HELLO claims, None if it is not a HELLO at all (a probe, a foreign client)."""
    if len(pkt) < _VERSION_PREFIX.size:
        return None
    magic, version = _VERSION_PREFIX.unpack_from(pkt)
    return version if magic == MAGIC else None


def unpack_hello(pkt: bytes) -> tuple[int, int, int, str, str, bytes]:
    """(flags, pid, rx_queue, name, run_id, direct address or b"") of a HELLO of this version; WireError
    if malformed."""
    if len(pkt) < _HELLO.size:
        raise WireError("short hello")
    magic, version, flags, pid, rx_queue, ln, lr = _HELLO.unpack_from(pkt)
    end = _HELLO.size + ln + lr
    if magic != MAGIC or version != VERSION:
        raise WireError("malformed hello")
    address = b""
    if flags & H_DIRECT:
        if len(pkt) <= end or pkt[end] == 0 or len(pkt) != end + 1 + pkt[end]:
            raise WireError("malformed hello")
        address = pkt[end + 1:]
    elif len(pkt) != end:
        raise WireError("malformed hello")
    try:
        name = pkt[_HELLO.size:_HELLO.size + ln].decode()
        run_id = pkt[_HELLO.size + ln:end].decode()
    except UnicodeDecodeError:
        raise WireError("hello name or run id is not UTF-8") from None
    return flags, pid, rx_queue, name, run_id, address


def pack_peers(peers: list[tuple[int, bytes, bool, int]]) -> bytes:
    return json.dumps([[n, a.hex(), bool(fd), int(cap)] for n, a, fd, cap in peers]).encode()


def unpack_peers(pkt: bytes) -> list[tuple[int, bytes, bool, int]]:
    try:
        return [(int(n), bytes.fromhex(a), bool(fd), int(cap)) for n, a, fd, cap in json.loads(pkt)]
    except (ValueError, TypeError) as e:
        raise WireError(f"bad peer list from the hub: {e}") from None


def pack_ack(status: int, number: int, seq: int) -> bytes:
    return ACK.pack(MAGIC, VERSION, status, number, seq)


def unpack_ack(pkt: bytes) -> tuple[int, int, int, int]:
    """(version, status, node number, last seq); WireError if it is not an ACK."""
    if len(pkt) != ACK.size or not pkt.startswith(MAGIC):
        raise WireError("not a hil local bus hub (bad handshake)")
    _, version, status, number, seq = ACK.unpack(pkt)
    return version, status, number, seq


# --- node list (answer to a query) -----------------------------------------------------------------------


@dataclass(frozen=True)
class NodeInfo:
    """One node on a channel as the hub sees it.

    delivered: frames the hub accepted into this node's queue; dropped: frames it dropped for this node
    because that queue was full (delivered + dropped = every frame addressed to the node); queued: of
    the delivered, those the node has not read yet as far as the hub knows (nodes report what they read
    in steps, so this may be a little high); sent: frames this node sent.
    """

    number: int
    pid: int
    name: str
    run_id: str
    rx_queue: int
    sent: int
    delivered: int
    dropped: int
    queued: int


def pack_nodes(nodes: list[NodeInfo]) -> bytes:
    return json.dumps([asdict(n) for n in nodes]).encode()


def unpack_nodes(pkt: bytes) -> list[NodeInfo]:
    try:
        return [NodeInfo(**d) for d in json.loads(pkt)]
    except (ValueError, TypeError) as e:
        raise WireError(f"bad node list from the hub: {e}") from None
