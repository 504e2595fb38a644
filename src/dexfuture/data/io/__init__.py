"""The dexfuture dataset format (schema v1): reader, writer, windowed sampler and their shared checks.

Layout of a dataset directory (see :mod:`dexfuture.data.schema` for the fields)::

    <ds>/info.json         metadata, declared fields, episode table (+ per-episode sha256)
    <ds>/stats.json        per float field: mean/std/min/max (per-frame shape) and count
    <ds>/data.zarr/<f>     per-frame field f, shape (num_frames, *shape), episodes concatenated
    <ds>/data.zarr/episode/<f>  per-episode field f, shape (num_episodes, *shape)

Every array is chunked along its first axis only and compressed with zstd with the
frame checksum enabled, so a corrupted chunk fails loudly on decode. Chunks are always
written (also all-zero ones), so a missing chunk file is detected instead of silently
read back as zeros. ``info.json`` additionally stores the sha256 of every episode's
slice of every field, which :meth:`DemoDataset.verify` checks.

Modules: :mod:`.writer` (:class:`DatasetWriter`), :mod:`.reader` (:class:`DemoDataset`),
:mod:`.windows` (:class:`WindowDataset`, the torch adapter) and :mod:`.validation` (what the
reader and writer share: file names, JSON, checksums, info/stats/meta/array checks).
"""

from dexfuture.data.errors import DatasetError
from dexfuture.data.io.reader import DEFAULT_HORIZONS, DemoDataset
from dexfuture.data.io.validation import write_json_atomic
from dexfuture.data.io.windows import WindowDataset
from dexfuture.data.io.writer import DatasetWriter

__all__ = [
    "DEFAULT_HORIZONS",
    "DatasetError",
    "DatasetWriter",
    "DemoDataset",
    "WindowDataset",
    "write_json_atomic",
]
