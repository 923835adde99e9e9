"""A run's database: what is stored, how it is checked, and its files on disk.

- ``database``: ``Database``, how every database of ours is written (transactions, a full
  disk, checkpoints) and opened read-only; runs and experiments build on it.
- ``store``: ``RunStore``, reading and writing one run (one transaction per iteration).
- ``reader``: ``RunReader``, the one reader of a run: typed records from one snapshot.
- ``schema``: the tables, the schema version, and upgrades of older databases.
- ``integrity``: SQLite's structural check and the checksum beside every blob.
- ``files``: whether the files can be written, the writer lock, and a full disk.
- ``backup``: a consistent, checked copy of a running run.
- ``errors``: ``StoreError`` and ``DamagedDatabase``, each one line for the user.
"""

from coordinator.storage.database import read_only_uri
from coordinator.storage.errors import DamagedDatabase, StoreError
from coordinator.storage.files import WriterLock, check_writable
from coordinator.storage.schema import SCHEMA_VERSION, is_run_database
from coordinator.storage.store import STATE_TABLES, RunStore, encoding_json

__all__ = [
    "SCHEMA_VERSION",
    "STATE_TABLES",
    "DamagedDatabase",
    "RunStore",
    "StoreError",
    "WriterLock",
    "check_writable",
    "encoding_json",
    "is_run_database",
    "read_only_uri",
]
