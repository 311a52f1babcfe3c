"""ROS 1 bag recovery: a record-by-record scan of a bag rosbags cannot open.

When the index is damaged or missing, or the bag is unindexed or truncated, :func:`_scan` walks
the records (resynchronising on the next ``op=`` header field after garbage) and keeps every
readable connection and message; the complete messages of a cut chunk are kept too. Inside a
chunk, each run of plain message records is read by one compiled pass (:func:`_message_run`);
any other record goes through the record-by-record walk, which reads the same. What is
lost is counted in :class:`~cubelog.parsers.base.Damage`.
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from cubelog.jit import njit
from cubelog.parsers._bytes import load_u32, readonly
from cubelog.parsers.base import Damage
from cubelog.parsers.ros1_records import (
    _OP_BAGHEADER,
    _OP_CHUNK,
    _OP_CONN,
    _OP_IDX,
    _OP_MSG,
    MAGIC,
    _Conn,
    _decompressor,
    _fields,
    _Msgs,
    _normalize_type,
    _time,
    _u32,
)

_OP_FIELD = b"\x04\x00\x00\x00op="
_NEEDS = {_OP_MSG: ("conn", "time"), _OP_CONN: ("conn", "topic"), _OP_CHUNK: ("size",)}
_MAX_HEADER = 1 << 16
_MAX_CUT_CHUNK = 1 << 30  # bytes a cut chunk may decompress to (a header's size is 32 bits)


def _record_ok(buf: bytes, p: int) -> bool:
    """Whether a well-formed record (header fields, op, required fields, lengths) starts at p."""
    n = len(buf)
    if p < 0 or p + 8 > n:
        return False
    (hlen,) = struct.unpack_from("<I", buf, p)
    if not 6 <= hlen <= _MAX_HEADER or p + 8 + hlen > n:
        return False
    try:
        h = _fields(buf[p + 4 : p + 4 + hlen])
    except ValueError:
        return False
    op = h.get("op", b"")
    if len(op) != 1 or op[0] not in (_OP_MSG, _OP_BAGHEADER, _OP_IDX, _OP_CHUNK, 6, _OP_CONN):
        return False
    if not all(k in h for k in _NEEDS.get(op[0], ())):
        return False
    (dlen,) = struct.unpack_from("<I", buf, p + 4 + hlen)
    return p + 8 + hlen + dlen <= n


_NAME_OP, _NAME_CONN, _NAME_TIME = (int.from_bytes(n, "little") for n in (b"op", b"conn", b"time"))


@njit(cache=True, nogil=True)
def _message_run(
    buf: npt.NDArray[np.uint8],
    start: int,
    conn: npt.NDArray[np.int64],
    time: npt.NDArray[np.int64],
    dstart: npt.NDArray[np.int64],
    dlen: npt.NDArray[np.int64],
) -> tuple[int, int]:
    """The well-formed message-data records from ``start`` on, up to the first record that is
    anything else (one compiled pass over a chunk's records).

    A record is taken when the record-by-record walk would read it as a message: its header
    (at most ``_MAX_HEADER`` bytes) is whole ``u32 len, name=value`` fields, its last ``op``
    field's value starts with 2, its last ``conn`` value is 4 bytes and its last ``time`` value
    8, and its data lies inside ``buf``.

    Returns:
        (messages found, where the walk stops: at the first other record, or ``len(buf)``).
    """
    n = len(buf)
    p: Any = start
    k = 0
    cap = len(conn)
    while p < n and k < cap:
        if p + 4 > n:
            break
        hlen = np.int64(load_u32(buf, p))
        if hlen > _MAX_HEADER or p + 8 + hlen > n:
            break
        q = p + 4
        hend = q + hlen
        op: Any = -1
        c: Any = -1
        t: Any = -1
        ok = True
        while q < hend:
            if q + 4 > hend:
                ok = False
                break
            size = np.int64(load_u32(buf, q))
            q += 4
            if q + size > hend:
                ok = False
                break
            eq = -1
            for j in range(size):
                if buf[q + j] == 61:  # '='
                    eq = j
                    break
            if eq < 0:
                ok = False
                break
            v = q + eq + 1
            vlen = size - eq - 1
            name: Any = 0
            for j in range(min(eq, 4)):  # the name's first bytes, little-endian
                name |= np.int64(buf[q + j]) << (8 * j)
            if eq == 2 and name == _NAME_OP:
                op = np.int64(buf[v]) if vlen >= 1 else 256
            elif eq == 4 and name == _NAME_CONN:
                c = -2
                if vlen == 4:
                    c = np.int64(load_u32(buf, v))
            elif eq == 4 and name == _NAME_TIME:
                t = -2
                if vlen == 8:
                    t = np.int64(load_u32(buf, v)) * 1_000_000_000 + np.int64(load_u32(buf, v + 4))
            q += size
        if not ok or op != 2 or c < 0 or t < 0:
            break
        ds = hend + 4
        dl = np.int64(load_u32(buf, hend))
        if ds + dl > n:
            break
        conn[k] = c
        time[k] = t
        dstart[k] = ds
        dlen[k] = dl
        k += 1
        p = ds + dl
    return k, p


def _resync(buf: bytes, start: int) -> int:
    """The start of the next well-formed record at or after ``start`` (``len(buf)`` if none).

    Every record header holds an ``op`` field (``04 00 00 00 'op='``); the record starts at most
    a few fields before it.
    """
    q = buf.find(_OP_FIELD, start)
    while q >= 0:
        for p in range(max(start, q - 4 - 256), q - 3):
            if _record_ok(buf, p):
                return p
        q = buf.find(_OP_FIELD, q + 1)
    return len(buf)


def _scan(data: bytes, damage: Damage) -> tuple[list[_Conn], dict[int, _Msgs]]:
    """Walk the records of a (damaged) bag from the start, keeping all that can be read."""
    conns: dict[int, _Conn] = {}
    msgs: dict[int, _Msgs] = {}
    times: dict[int, list[int]] = {}

    def skip_bad(buf: bytes, pos: int, top: bool) -> int:
        """Resynchronise after a damaged record at ``pos``; return where to go on (or -1)."""
        nxt = _resync(buf, pos + 1)
        if nxt >= len(buf):
            return -1
        damage.bad_frames += 1
        damage.bytes_skipped += nxt - pos
        where = f"byte {pos}" if top else f"byte {pos} of a chunk"
        damage.warn(f"damaged record at {where}; {nxt - pos} bytes skipped to the next record")
        return nxt

    def file_of(cid: int) -> tuple[list[bytes], list[int]]:
        """The payload and time lists a connection's scanned messages go to."""
        m = msgs.setdefault(cid, _Msgs())
        if not m.parts:
            m.parts.append([])
        part = m.parts[0]
        assert isinstance(part, list)
        return part, times.setdefault(cid, [])

    def messages_from(buf: bytes, pos: int) -> int:
        """The run of plain message records at ``pos`` (compiled), filed as the walk below
        files each; returns where it stopped."""
        arr = readonly(buf)
        cap = (len(buf) - pos) // 46 + 1  # a message record is at least 46 bytes
        conn, t = np.empty(cap, np.int64), np.empty(cap, np.int64)
        ds, dl = np.empty(cap, np.int64), np.empty(cap, np.int64)
        k, stop = _message_run(arr, pos, conn, t, ds, dl)
        if k:
            conn, t, ds, dl = conn[:k], t[:k], ds[:k], dl[:k]
            ids, first = np.unique(conn, return_index=True)
            for cid in ids[np.argsort(first)].tolist():  # in the order they first appear
                sel = np.flatnonzero(conn == cid)
                part, stamps = file_of(cid)
                pairs = zip(ds[sel].tolist(), dl[sel].tolist(), strict=True)
                part.extend([buf[a : a + b] for a, b in pairs])
                stamps.extend(t[sel].tolist())
        return int(stop)

    def walk(buf: bytes, start: int, top: bool) -> int:
        pos, n = start, len(buf)
        while pos < n:
            if not top:  # a chunk's records: runs of messages in one compiled pass
                pos = messages_from(buf, pos)
                if pos >= n:
                    break
            if pos + 4 > n:
                if top:
                    damage.truncated = True
                return pos
            (hlen,) = struct.unpack_from("<I", buf, pos)
            if pos + 8 + hlen > n or hlen > _MAX_HEADER:
                nxt = skip_bad(buf, pos, top)
                if nxt < 0:
                    if top:
                        damage.truncated = True
                    return pos
                pos = nxt
                continue
            try:
                h = _fields(buf[pos + 4 : pos + 4 + hlen])
            except ValueError:
                nxt = skip_bad(buf, pos, top)
                if nxt < 0:
                    return pos
                pos = nxt
                continue
            (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
            dstart = pos + 8 + hlen
            if dstart + dlen > n and not (top and h.get("op") == bytes([_OP_CHUNK])):
                nxt = skip_bad(buf, pos, top)
                if nxt >= 0:
                    pos = nxt
                    continue
            if dstart + dlen > n:
                if top:
                    damage.truncated = True
                # a cut chunk: try what can be decompressed
                if h.get("op") == bytes([_OP_CHUNK]):
                    _partial_chunk(h, buf[dstart:], walk, damage)
                return pos
            op = h.get("op", b"\x00")[:1]
            try:
                if op == bytes([_OP_CONN]):
                    cid = _u32(h, "conn")
                    ch = _fields(buf[dstart : dstart + dlen])
                    if cid not in conns:
                        conns[cid] = _Conn(
                            cid,
                            h["topic"].decode("utf-8", "replace"),
                            _normalize_type(ch["type"].decode("utf-8", "replace")),
                            ch.get("message_definition", b"").decode("utf-8", "replace"),
                            ch.get("callerid", b"").decode("utf-8", "replace"),
                        )
                elif op == bytes([_OP_MSG]):
                    cid = _u32(h, "conn")
                    t = _time(h, "time")
                    part, stamps = file_of(cid)
                    part.append(buf[dstart : dstart + dlen])
                    stamps.append(t)
                elif op == bytes([_OP_CHUNK]) and top:
                    comp = h.get("compression", b"none").decode("latin-1")
                    try:
                        inner = _decompressor(comp)(buf[dstart : dstart + dlen])
                    except Exception as exc:  # bz2/lz4 raise several kinds on bad data
                        damage.bad_frames += 1
                        damage.warn(f"chunk at byte {pos} cannot be decompressed ({exc})")
                        inner = b""
                    end = walk(inner, 0, False)
                    if end != len(inner):
                        damage.bad_frames += 1
                        damage.warn(f"chunk at byte {pos} is damaged after byte {end} of it")
            except (ValueError, KeyError, UnicodeDecodeError) as exc:
                damage.bad_frames += 1
                damage.warn(f"record at byte {pos} is damaged ({exc}); skipped")
            pos = dstart + dlen
        return pos

    end = walk(data, len(MAGIC), True)
    if end < len(data) and not damage.truncated:
        damage.bytes_skipped += len(data) - end
        damage.warn(f"records unreadable from byte {end}; {len(data) - end} bytes skipped")
    for cid, ts in times.items():
        msgs[cid].times.append(np.array(ts, dtype=np.int64))
    orphans = [cid for cid in msgs if cid not in conns]
    for cid in orphans:
        n = msgs.pop(cid).count()
        damage.bad_frames += n
        damage.warn(f"{n} message(s) of connection {cid} have no connection record; dropped")
    return list(conns.values()), msgs


def _partial_chunk(
    h: dict[str, bytes], comp: bytes, walk: Callable[[bytes, int, bool], int], damage: Damage
) -> None:
    """Walk what the start of a cut chunk decompresses to (``comp``: its data up to the cut).

    An lz4 chunk is decoded to its last whole sequence (:func:`lz4_frame_prefix`); a bz2 one
    only to its last whole bz2 block (900 kB: a chunk is usually one, so nothing comes back).
    """
    name = h.get("compression", b"none").decode("latin-1")
    inner = b""
    try:
        if name == "none":
            inner = comp
        elif name == "bz2":
            inner = bz2.BZ2Decompressor().decompress(comp)
        elif name == "lz4":
            from cubelog.parsers.lz4_prefix import lz4_frame_prefix  # a cut chunk only

            try:
                size = _u32(h, "size") or _MAX_CUT_CHUNK
            except (KeyError, ValueError):
                size = _MAX_CUT_CHUNK  # the decoder allocates what the bytes can fill
            inner = lz4_frame_prefix(comp, min(size, _MAX_CUT_CHUNK))
    except Exception:  # partial data: keep nothing from this chunk
        inner = b""
    if inner:
        end = walk(inner, 0, False)
        damage.warn(
            f"the last chunk is cut: the messages in the first {end} of the {len(inner)} "
            f"bytes it decompresses to are kept"
        )
