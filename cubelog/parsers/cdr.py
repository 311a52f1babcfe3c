"""Bulk (vectorised) ROS message serialisation: CDR (ROS 2) and ROS 1, to and from columns.

Most ROS topics in a flight log carry messages of one fixed shape: the same frame id, the same
joint names, the same sequence lengths. Every message of such a topic then has the same size and
its numeric fields sit at the same byte offsets, so a whole topic can be decoded with one
``np.frombuffer`` over the joined payloads with a structured dtype (:func:`decode_bulk`) and
encoded by filling a structured array (:func:`encode_bulk`). A :class:`Layout` describes one
such shape; every layout is checked against rosbags' own serialiser when it is made. Messages
that do not fit one layout are decoded one by one with rosbags (:func:`decode_each`);
:func:`decode_auto` does both (bulk per shape, rosbags for the rest) and is what readers call.

Column naming (shared by every cubelog ROS reader):

- leaf field paths joined by ``.`` (``angular_velocity.x``, ``pose.position.z``);
- elements of fixed arrays and of sequences as ``field[i]`` (``orientation_covariance[8]``,
  ``position[1]``, ``transforms[0].transform.translation.x``);
- numeric columns keep the dtype of the ROS field (float64 stays float64, uint32 stays uint32);
  ``bool`` becomes numpy ``bool``;
- strings (and string arrays) are not columns: when constant over the topic they go to
  ``static`` under their path (``header.frame_id``, ``name``); varying strings are dropped;
- numeric arrays with more than :data:`MAX_ARRAY_COLUMNS` elements (images, point clouds) are
  dropped;
- the header stamp columns ``header.stamp.sec`` / ``header.stamp.nanosec`` (the same names for
  ROS 1 in rosbags) are turned into ``time_ns`` by :func:`header_time_ns`.

CDR (``ros1=False``): a 4-byte encapsulation header ``00 01 00 00`` (little endian), every
primitive aligned to its size relative to the byte after the header, strings as uint32 length
(including the NUL) plus bytes, sequences as uint32 count plus elements. ROS 1 (``ros1=True``):
no header, no alignment, strings without NUL.

The code lives in :mod:`~cubelog.parsers.cdr_layout` (layouts and bulk encoding) and
:mod:`~cubelog.parsers.cdr_decode` (bulk decoding); this module keeps the names every reader and
writer uses.
"""

from __future__ import annotations

from cubelog.parsers.cdr_decode import (
    CLOCK_MISMATCH_NS,
    decode_array,
    decode_auto,
    decode_bulk,
    decode_each,
    header_time_ns,
)
from cubelog.parsers.cdr_layout import (
    _INDEX_RE,
    _PRIMITIVES,
    CDR_HEADER,
    MAX_ARRAY_COLUMNS,
    Layout,
    as_payloads,
    default_message,
    encode_bulk,
    layout_for_topic,
    layout_from_message,
)

__all__ = [
    "CDR_HEADER",
    "CLOCK_MISMATCH_NS",
    "MAX_ARRAY_COLUMNS",
    "_INDEX_RE",
    "_PRIMITIVES",
    "Layout",
    "as_payloads",
    "decode_array",
    "decode_auto",
    "decode_bulk",
    "decode_each",
    "default_message",
    "encode_bulk",
    "header_time_ns",
    "layout_for_topic",
    "layout_from_message",
]
