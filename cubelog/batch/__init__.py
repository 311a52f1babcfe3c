"""Fleet analysis: ``cubelog batch`` over many logs, on a local process pool or Dask.

- :mod:`cubelog.batch.discover`: find the logs under some paths, and their content hashes;
- :mod:`cubelog.batch.engine`: map a function over items, locally or on ``dask.distributed``;
- :mod:`cubelog.batch.task`: one log in, its table rows out (runs in a worker);
- :mod:`cubelog.batch.store`: the resumable table (part files, ``flights.parquet``/``.csv``);
- :mod:`cubelog.batch.run`: the batch itself.
"""

from __future__ import annotations

from cubelog.batch.engine import ENGINES, EngineSpec, Outcome, run_map
from cubelog.batch.run import BatchSummary, run_batch

__all__ = ["ENGINES", "BatchSummary", "EngineSpec", "Outcome", "run_batch", "run_map"]
