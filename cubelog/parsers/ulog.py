"""PX4 ULog (``.ulg``): reader through pyulog (its data records in bulk), and a vectorised writer.

Reading
    One :class:`~cubelog.table.Topic` per (message name, multi id), named ``name[multi_id]``
    (``sensor_combined[0]``, ``actuator_outputs[1]``); its type is the ULog format name and its
    columns are pyulog's flattened field names (``gyro_rad[0]``, ``q[3]``) without ``timestamp``.
    ``time_ns`` is the ``timestamp`` field (µs) × 1000. In PX4 logs this is time since boot, not
    since the Unix epoch, and ``meta.start_ns`` stays ``None``; in logs written by cubelog
    (``sys_name == "cubelog"``) it is Unix time and ``meta.start_ns`` is set. Topics stamped 0
    (old PX4 ``ekf2_innovations``, ``sensor_preflight``, ``test_motor``) are reported in
    ``damage.zero_timestamps`` by :func:`~cubelog.parsers.base.check_times`.
    Parameters go to ``meta.params``, logged strings to ``meta.text``, info records to
    ``meta.metadata["ulog.info"]`` (multi-info joined, in ``"ulog.info_multiple"``), changed
    parameters to ``"ulog.changed_params"`` and the header to ``"ulog.header"``. Dropouts,
    corruption found by pyulog and a truncated last record are recorded in ``damage``.

Writing
    :func:`write` writes one ULog message format per topic, ``cubelog_<name>`` (see
    :func:`ulog_topic_name`), with ``uint64_t timestamp`` first (µs since the Unix epoch,
    ``time_ns`` floored to µs) and one field per column: float columns as ``double``, integer
    columns as the same integer type, ``bool`` as ``bool``. Dots become underscores
    (``angular_velocity.x`` -> ``angular_velocity_x``); columns ``x[0] .. x[n-1]`` become one
    array field ``double x[n]``,
    which pyulog reads back as ``x[0] .. x[n-1]``. Metadata records go to info strings
    ``record/key`` (``cubelog.vehicle/toml``), as multi-info continuation records when a value is
    longer than one record allows; each topic's ROS name, type, frame, units, static values and
    column names are kept as JSON in the info ``cubelog_topic:<ulog name>`` so that
    :func:`schema_topics` can restore the original topics.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.errors import LogFormatError
from cubelog.parsers import ulog_bulk
from cubelog.parsers.base import (
    Damage,
    FileWindows,
    LogMeta,
    ParsedLog,
    Progress,
    ReaderBase,
    check_times,
)
from cubelog.parsers.pagealloc import without_hugepage_advice
from cubelog.parsers.ulog_format import MAGIC as MAGIC
from cubelog.parsers.ulog_format import MAX_RECORD as MAX_RECORD
from cubelog.parsers.ulog_format import SYNC as SYNC
from cubelog.parsers.ulog_write import _ARRAY_COL as _ARRAY_COL
from cubelog.parsers.ulog_write import _LEVELS as _LEVELS
from cubelog.parsers.ulog_write import _field_name as _field_name
from cubelog.parsers.ulog_write import _fields_for as _fields_for
from cubelog.parsers.ulog_write import _info as _info
from cubelog.parsers.ulog_write import _info_records as _info_records
from cubelog.parsers.ulog_write import _interleave as _interleave
from cubelog.parsers.ulog_write import _jsonable as _jsonable
from cubelog.parsers.ulog_write import _level as _level
from cubelog.parsers.ulog_write import _param as _param
from cubelog.parsers.ulog_write import _record as _record
from cubelog.parsers.ulog_write import _ulog_type as _ulog_type
from cubelog.parsers.ulog_write import _unique as _unique
from cubelog.parsers.ulog_write import schema_topics as schema_topics
from cubelog.parsers.ulog_write import ulog_topic_name as ulog_topic_name
from cubelog.parsers.ulog_write import write as write
from cubelog.table import Topic

FORMAT = "ulog"


def detect(path: Path, head: bytes) -> bool:
    """Whether a file is a ULog.

    Args:
        path: The file (unused: detection is by content).
        head: The first bytes of the file.

    Returns:
        True when ``head`` starts with the ULog magic ``ULog\\x01\\x12\\x35``.
    """
    return head[: len(MAGIC)] == MAGIC


class _Runaway(Exception):
    """pyulog stopped making progress through the file (it can loop on damaged input)."""


class _GuardedFile(io.BytesIO):
    """A BytesIO that stops pyulog when it reads record headers without moving forward.

    pyulog seeks back by the announced record size after a corrupt record, which moves the
    file position backwards when the record was cut by the end of the file and loops forever.
    """

    def __init__(self, data: bytes) -> None:
        super().__init__(data)
        self._last_header = -1
        self._stalls = 0
        self.ended = False  # a record header read came back short: pyulog met the end

    def read(self, size: int | None = -1, /) -> bytes:
        if size == 3:
            pos = self.tell()
            if pos <= self._last_header:
                self._stalls += 1
                if self._stalls > 64:
                    raise _Runaway(f"no progress at byte {pos}")
            self._last_header = max(self._last_header, pos)
            head = super().read(3)
            self.ended = self.ended or len(head) < 3
            return head
        return super().read(size)


def _finalize_partial(ulog: Any) -> None:
    """Turn the subscriptions pyulog filled before an exception into its data list."""
    from pyulog import ULog

    subs = getattr(ulog, "_subscriptions", {})
    while subs:
        _, value = subs.popitem()
        if len(value.buffer) > 0:
            with contextlib.suppress(Exception):
                ulog._data_list.append(ULog.Data(value))
    ulog._data_list.sort(key=lambda ds: (ds.name, ds.multi_id))


def _pyulog(data: bytes) -> tuple[Any, str, str | None, bool]:
    """pyulog's parse of ``data``: (its ``ULog``, what it printed, why it stopped early or
    None, whether it read up to the end: pyulog also stops quietly at a record too short for
    its fields)."""
    from pyulog import ULog

    out = io.StringIO()
    ulog = ULog(None)
    failed: str | None = None
    guarded = _GuardedFile(data)
    with contextlib.redirect_stdout(out):
        try:
            ulog._load_file(guarded, None)
        except RecursionError:
            failed = "nested message formats refer to themselves"
        except Exception as exc:  # pyulog raises many kinds on damaged input
            failed = f"{type(exc).__name__}: {exc}"
    return ulog, out.getvalue(), failed, guarded.ended


class Reader(ReaderBase):
    """Reads a ULog file with pyulog, its data records in bulk (:mod:`cubelog.parsers.ulog_bulk`).

    Args:
        path: The ``.ulg`` file.
        bulk: Gather the data records in bulk when pyulog would read them plainly (the result
            is pyulog's either way); False: pyulog reads every record.
    """

    def __init__(self, path: Path | str, *, bulk: bool = True) -> None:
        super().__init__(path)
        self._size: int | None = None
        self._bulk = bulk

    def open(self) -> None:
        """Check that the file can be read and starts with the ULog magic.

        Raises:
            LogFormatError: When the file cannot be read or is not a ULog.
        """
        try:
            with self.path.open("rb") as f:
                head = f.read(16)
                self._size = os.fstat(f.fileno()).st_size
        except OSError as exc:
            raise LogFormatError(self.path, f"cannot read: {exc.strerror or exc}") from None
        if len(head) < 16:
            raise LogFormatError(self.path, "file too short for a ULog header (16 bytes)", 0)
        if not detect(self.path, head):
            raise LogFormatError(self.path, "not a ULog file (bad magic)", 0)

    def close(self) -> None:
        """Forget the file's size."""
        self._size = None

    @without_hugepage_advice  # the columns' pages found without compaction stalls
    def read(
        self, topics: Collection[str] | None = None, progress: Progress | None = None
    ) -> ParsedLog:
        """Parse the whole log.

        Args:
            topics: Only return these topics, by ``name[multi_id]`` or by message name (all
                instances); the others are listed in ``undecoded``.
            progress: Called with (bytes done, total bytes).

        Returns:
            The topics, metadata and damage.

        Raises:
            LogFormatError: When not even the header and definitions can be parsed.
        """
        if self._size is None:
            self.open()
        if progress:
            progress(0, self._size or 0)
        damage = Damage()
        wanted = set(topics) if topics is not None else None
        with FileWindows(self.path, ulog_bulk.WINDOW) as fw:
            total = fw.total
            half = _halves(progress, total)
            sv = ulog_bulk.survey(fw, half[0])
            plain = self._bulk and sv.plain()
            whole = b"" if plain else fw.read_all()
            ulog, printed, failed, ended = _pyulog(sv.stripped if plain else whole)
            lines = None
            if plain and failed is None and ended:
                lines = ulog_bulk.fill(ulog, sv, fw, printed, wanted, half[1])
            if plain and lines is None:  # not parsed as planned: pyulog, whole
                whole = fw.read_all()
                ulog, printed, failed, _ = _pyulog(whole)
        # the file as it was at open (a log that grows meanwhile is read as surveyed)
        cut = sv.cut_short or (lines is None and len(whole) < sv.size)
        del sv, whole
        ulog_bulk.READS["whole" if lines is None else "bulk"] += 1
        printed += "".join(f"{line}\n" for line in lines or ())
        if failed is not None:
            _finalize_partial(ulog)
            if not ulog._message_formats and not ulog._data_list:
                raise LogFormatError(self.path, f"cannot parse ULog: {failed}", 16)
            damage.warn(f"parsing stopped early ({failed}); kept what was read before")
            damage.truncated = True
        for line in dict.fromkeys(x.strip() for x in printed.splitlines() if x.strip()):
            damage.warn(f"pyulog: {line}")
        if ulog.file_corruption:
            damage.bad_frames += 1
            damage.warn("pyulog found corrupt data and skipped part of the file")
        if cut:
            damage.truncated = True
            damage.warn("the file ends inside a record (truncated)")
        dropouts = ulog.dropouts
        if dropouts:
            ms = sum(int(d.duration) for d in dropouts)
            damage.warn(f"{len(dropouts)} logging dropout(s), {ms} ms lost in total")

        meta = self._meta(ulog)
        cubelog_written = meta.metadata.get("ulog.info", {}).get("sys_name") == "cubelog"
        result: dict[str, Topic] = {}
        undecoded: dict[str, tuple[str, int]] = {}
        for ds in sorted(ulog.data_list, key=_first_time):
            name = f"{ds.name}[{ds.multi_id}]"
            if "timestamp" not in ds.data:
                undecoded[name] = (ds.name, len(next(iter(ds.data.values()), ())))
                damage.warn(f"{name}: no timestamp field; not decoded")
                continue
            ts = ds.data["timestamp"]
            if wanted is not None and name not in wanted and ds.name not in wanted:
                undecoded[name] = (ds.name, len(ts))
                continue
            big = ts > np.uint64((2**63 - 1) // 1000)
            # in place where the field is a column of its own (the bulk read's): no copy
            ts = ts if ts.flags.c_contiguous and ts.flags.writeable else ts.copy()
            if big.any():
                damage.warn(f"{name}: {int(big.sum())} timestamp(s) out of range; set to 0")
                ts[big] = 0
            time_ns = ts.view(np.int64)
            time_ns *= 1000
            cols = {k: np.ascontiguousarray(v) for k, v in ds.data.items() if k != "timestamp"}
            topic = Topic(name, ds.name, time_ns, cols)
            result[name] = check_times(topic, damage)
        if not result and not undecoded:
            damage.truncated = True
            damage.warn(
                f"no logged data after the header and definitions ({total} bytes): "
                "the file is cut or empty"
            )
        if cubelog_written and result:
            meta.start_ns = min(int(t.time_ns[0]) for t in result.values() if len(t))
        if progress:
            progress(total, total)
        return ParsedLog(str(self.path), FORMAT, result, meta, damage, undecoded)

    @staticmethod
    def _meta(ulog: Any) -> LogMeta:
        meta = LogMeta()
        info: dict[str, str] = {}
        for key, value in ulog.msg_info_dict.items():
            rec, sep, sub = key.partition("/")
            if sep and rec and sub:
                meta.metadata.setdefault(rec, {})[sub] = str(value)
            else:
                info[key] = _to_str(value)
        multi: dict[str, str] = {}
        for key, sets in ulog.msg_info_multiple_dict.items():
            joined = ["".join(_to_str(v) for v in values) for values in sets]
            rec, sep, sub = key.partition("/")
            if sep and rec and sub:
                meta.metadata.setdefault(rec, {})[sub] = joined[-1] if joined else ""
            else:
                multi[key] = "\n".join(joined)
        meta.metadata["ulog.info"] = info
        if multi:
            meta.metadata["ulog.info_multiple"] = multi
        meta.metadata["ulog.header"] = {
            "file_version": str(ulog._file_version),
            "start_timestamp_us": str(ulog.start_timestamp),
            "compat_flags": " ".join(str(x) for x in ulog._compat_flags),
            "incompat_flags": " ".join(str(x) for x in ulog._incompat_flags),
            "time_base": "unix" if info.get("sys_name") == "cubelog" else "boot",
        }
        for name, value in ulog.initial_parameters.items():
            with contextlib.suppress(TypeError, ValueError):
                meta.params[str(name)] = float(value)
        changed = {f"{name}@{int(t)}us": str(v) for t, name, v in ulog.changed_parameters}
        if changed:
            meta.metadata["ulog.changed_params"] = changed
        text: list[tuple[int, str, str]] = [
            (int(m.timestamp) * 1000, m.log_level_str(), str(m.message))
            for m in ulog.logged_messages
        ]
        for msgs in ulog.logged_messages_tagged.values():
            text.extend((int(m.timestamp) * 1000, m.log_level_str(), str(m.message)) for m in msgs)
        text.sort(key=lambda x: x[0])
        meta.text = text
        return meta


def _halves(progress: Progress | None, total: int) -> tuple[Progress | None, Progress | None]:
    """``progress`` split over the reader's two walks of the file."""
    if progress is None:
        return None, None
    p = progress
    return (lambda d, _t: p(d // 2, total)), (lambda d, _t: p(total // 2 + d // 2, total))


def _first_time(ds: Any) -> tuple[int, str, int]:
    ts = ds.data.get("timestamp")
    first = int(ts[0]) if ts is not None and len(ts) else 0
    return (first, ds.name, ds.multi_id)


def _to_str(value: object) -> str:
    if isinstance(value, bytes | bytearray):
        return bytes(value).hex()
    return str(value)
