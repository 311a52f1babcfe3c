"""Files cubelog writes, read with the reference libraries (mcap with CRC validation, mcap_ros2,
rosbags, pymavlink, pyarrow, a YAML 1.1 reader): the defects users found stay fixed."""

from __future__ import annotations

import io
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from helpers import schema_topics

from cubelog.parsers import export, mcap, read_log, ros2, tlog
from cubelog.parsers.base import LogMeta
from cubelog.parsers.convert import convert_log
from cubelog.table import Topic

LONG_TOML = "\n".join(
    f'key_{i} = "a value long enough to need several chunks {i}"' for i in range(12)
)


def _meta() -> LogMeta:
    return LogMeta(
        metadata={
            "cubelog.scenario": {"toml": LONG_TOML, "esc": "on", "crashed": "no", "mass": "2.40"}
        },
        params={"ESC_GAIN": 0.5},
    )


def test_mcap_reads_with_crc_validation_and_qos(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from ruamel.yaml import YAML

    path = tmp_path / "a.mcap"
    topics = schema_topics(300, seed=2)
    mcap.write(path, topics, _meta())
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            qos = YAML(typ="safe").load(ch.metadata["offered_qos_profiles"])
            assert isinstance(qos, list) and len(qos) == 1
            assert {"history", "depth", "reliability", "durability"} <= set(qos[0])
        n = sum(1 for _ in reader.iter_decoded_messages())
    assert n == sum(len(t) for t in topics)
    with path.open("rb") as f:  # the whole data section, chunk CRCs checked
        n2 = sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages())
    assert n2 == n


def test_tlog_statustext_chunks_are_numbered(tmp_path: Path) -> None:
    from pymavlink import mavutil

    path = tmp_path / "a.tlog"
    tlog.write(path, schema_topics(100, seed=1), _meta())
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    seqs: dict[int, list[int]] = defaultdict(list)
    while (msg := m.recv_match(type="STATUSTEXT")) is not None:
        seqs[msg.id].append(msg.chunk_seq)
    m.close()
    assert seqs and all(k != 0 for k in seqs)
    long = [s for s in seqs.values() if len(s) > 1]
    assert long, "the metadata TOML should need several chunks"
    for s in seqs.values():
        assert s == list(range(len(s)))
    back = read_log(path)
    assert back.meta.metadata["cubelog.scenario"]["toml"] == LONG_TOML


def test_csv_export_nan_comes_back_as_float(tmp_path: Path) -> None:
    import pyarrow.csv as pacsv

    t = np.arange(1, 6, dtype=np.int64) * 1_000_000
    cols = {
        "all_nan": np.full(5, np.nan),
        "some_nan": np.array([1.5, np.nan, 2.5, np.inf, -np.inf]),
        "count": np.arange(5, dtype=np.int64),
    }
    topic = Topic("/x", "custom/X", t, cols)
    for kind in ("csv", "parquet"):
        out = tmp_path / kind
        export.write(out, [topic], LogMeta(), kind=kind)
        back = read_log(out).topics["/x"]
        for k, v in cols.items():
            got = np.asarray(back.columns[k])
            assert got.dtype == v.dtype, (kind, k, got.dtype)
            np.testing.assert_array_equal(got, v)
    # pyarrow itself sees the text "nan" in the file (readable by any CSV reader as a float)
    table = pacsv.read_csv(
        io.BytesIO((tmp_path / "csv/topics/0000.csv").read_bytes()),
        convert_options=pacsv.ConvertOptions(null_values=[]),
    )
    assert np.isnan(table.column("all_nan").to_numpy()).all()


@pytest.mark.parametrize("name", ["tlog/vtol.tlog", "dataflash/test.BIN", "dataflash/small.BIN"])
@pytest.mark.parametrize("kind", ["parquet", "csv"])
def test_export_of_a_clean_log_reports_no_new_damage(
    real_dir: Path, tmp_path: Path, name: str, kind: str
) -> None:
    import pyarrow.parquet as pq

    src = read_log(real_dir / name)
    out = tmp_path / "out"
    convert_log(src, out, kind)
    back = read_log(out)
    assert set(back.damage.warnings) <= set(src.damage.warnings)
    assert back.damage.duplicate_timestamps == src.damage.duplicate_timestamps
    for n, t in src.topics.items():
        np.testing.assert_array_equal(back.topics[n].time_ns, t.time_ns)
    if kind == "parquet":  # pyarrow reads every table, with the same number of rows
        for e in __import__("json").loads((out / export.MANIFEST).read_text())["topics"]:
            assert pq.read_table(out / e["file"]).num_rows == e["count"]


def test_ros2_metadata_yaml_custom_data_stays_strings(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader
    from ruamel.yaml import YAML

    bag = tmp_path / "bag"
    ros2.write(bag, schema_topics(100, seed=4), _meta())
    y = YAML(typ="safe")
    y.version = (1, 1)  # on/no/yes are booleans in YAML 1.1
    doc = y.load((bag / "metadata.yaml").read_text())
    custom = doc["rosbag2_bagfile_information"]["custom_data"]
    assert custom["cubelog.scenario/esc"] == "on"
    assert custom["cubelog.scenario/crashed"] == "no"
    assert custom["cubelog.scenario/mass"] == "2.40"
    assert all(isinstance(v, str) for v in custom.values())
    with Reader(bag) as r:
        assert r.message_count == sum(len(t) for t in schema_topics(100, seed=4))
    back = read_log(bag)
    assert back.meta.metadata["cubelog.scenario"]["esc"] == "on"
    shutil.rmtree(bag)
