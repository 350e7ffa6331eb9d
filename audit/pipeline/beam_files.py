"""The files a Beam pipeline and its launching process share: values pickled to a work
location (any Beam filesystem: a local folder in process, gs://, s3://, hdfs:// on a
cluster), the pipeline's input elements staged there, and the worker spec shipped once
(:class:`Shipped`). Nothing here imports apache_beam until it touches a file."""

from __future__ import annotations

import functools
import pickle
from pathlib import Path


def write_pickle(value, path: str) -> str:
    """``value`` pickled to ``path`` (Beam's FileSystems: a local path in process, gs://,
    s3://, hdfs:// on a cluster), written under another name first and renamed, so a
    reader never sees half a file (a worker lost mid-write, its retry)."""
    import uuid

    from apache_beam.io.filesystems import FileSystems

    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    with FileSystems.create(tmp) as fh:
        fh.write(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
    if FileSystems.exists(path):
        FileSystems.delete([path])
    FileSystems.rename([tmp], [path])
    return path


def stage(elements: list[dict], work: str) -> list[dict]:
    """Each element pickled to a file of its own under ``work``; what the pipeline is
    given instead: ``{"first_rank", "file"}``. Beam pickles (and bz2-compresses) a
    ``Create``'s values into the pipeline it submits, and a Dask client ships them through
    the scheduler: that cost the launcher about 0.2 s of CPU per 1 000 items per pass."""
    return [{"first_rank": e["first_rank"],
             "file": write_pickle(e, f"{work}/in-{e['first_rank']:012d}.pkl")}
            for e in elements]


def read_pickle(path: str):
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(path) as fh:
        return pickle.loads(fh.read())


class Shipped:
    """A large value a pipeline's transforms need (the worker spec: the fitted plan with
    its kNN bank and feature statistics, the checked flatbuffer), pickled once to a file
    under ``folder`` (any Beam filesystem); the transforms carry its path. Beam pickles and
    bz2-compresses every transform several times as it builds and submits a pipeline: a
    spec inside them cost the launcher about 2 s of CPU per 30 000-row audit, growing with
    the calibration split. A process reads the file once (:func:`_shipped`); each value
    gets a name of its own under ``folder``, so a process that ran an earlier audit into
    the same folder never reads that audit's value from its cache."""

    def __init__(self, value, folder: str):
        import uuid

        self.path = write_pickle(value, f"{folder.rstrip('/')}/shipped-{uuid.uuid4().hex}.pkl")
        self._value = value

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.path, self._value = state["path"], None

    @property
    def value(self):
        if self._value is None:
            self._value = _shipped(self.path)
        return self._value

    def remove(self) -> None:
        from apache_beam.io.filesystems import FileSystems

        if FileSystems.exists(self.path):
            FileSystems.delete([self.path])


@functools.lru_cache(maxsize=2)
def _shipped(path: str):
    """A shipped value, read once per process and path (each value has a path of its own)."""
    return read_pickle(path)


def work_location(options: list[str], out_dir: Path) -> str:
    """Where the pipeline leaves its outputs for the launching process: under
    ``temp_location`` when given (a bucket every worker can write), else beside the
    audit (in-process and local worker processes)."""
    import uuid

    for o in options:
        if o.startswith("--temp_location="):
            return f"{o.split('=', 1)[1].rstrip('/')}/waste-audit-{uuid.uuid4().hex[:12]}"
    return str(Path(out_dir) / ".beam")


def clean_up(work: str) -> None:
    from apache_beam.io.filesystems import FileSystems

    if FileSystems.exists(work):
        FileSystems.delete([work])
